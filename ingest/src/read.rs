//! Reading recordings, sans IO: [`read_bytes`] works on a byte slice (a memory map in
//! [`read_file`]) and calls a visitor for every message.
//!
//! - Indexed when the file has an intact footer and summary: chunks are found through the
//!   chunk indexes, channels come from the summary.
//! - Linear otherwise (truncated file, damaged footer, no summary, or a summary whose chunk,
//!   metadata or attachment index points outside the file): records are scanned from
//!   the start. A record that runs past the end of the file ends the scan; a chunk whose CRC,
//!   compression or inner records are damaged is dropped whole and the scan goes on at the next
//!   record; a record with a damaged length makes the scan search for the next intact chunk.
//!
//! Either way every complete chunk is recovered and [`ReadReport::damage`] says what was
//! dropped. A chunk's messages are only handed out once the whole chunk has decompressed and
//! passed its CRC, so a damaged chunk never yields half of its messages.
//!
//! One exception: the last chunk of a file that was cut (a crash, a full disk, a copy that
//! stopped). Other writers make large chunks (the Python `mcap` writer: one per MiB), so
//! dropping it whole would lose up to a MiB of sensor data. Its compressed stream (zstd, lz4 or
//! none) is decoded as far as it goes and every complete inner record is handed out with
//! [`RawMessage::verified`] `false`: the chunk's CRC covers bytes that are not in the file, so
//! nothing checked them. [`ReadReport::unverified_messages`] counts them and the damage entry
//! for the lost tail says how many were salvaged.

use std::collections::BTreeMap;
use std::path::Path;

use mcap::records::{op, Record};

use crate::{IngestError, Result};

/// Magic bytes at both ends of an MCAP file.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// Largest chunk we agree to decompress (a damaged header could claim anything).
const MAX_CHUNK_UNCOMPRESSED: u64 = 1 << 30;
/// A chunk is believed to expand at most this much (real MCAP chunks stay far below; zstd on
/// sensor data gives 2–30×), so a crafted header cannot make the reader allocate more than
/// 256 × the bytes it actually holds (plus 1 MiB).
const MAX_COMPRESSION_RATIO: u64 = 256;

/// The largest uncompressed size a chunk of `compressed_len` bytes may claim.
fn uncompressed_bound(compressed_len: usize) -> u64 {
    (compressed_len as u64)
        .saturating_mul(MAX_COMPRESSION_RATIO)
        .saturating_add(1 << 20)
        .min(MAX_CHUNK_UNCOMPRESSED)
}

/// A channel as the file declares it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    /// Schema name, e.g. `sensor_msgs/msg/LaserScan`; empty when the channel has no schema.
    pub type_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
}

/// One message handed to the visitor. `data` is the CDR payload.
#[derive(Debug)]
pub struct RawMessage<'a> {
    pub channel: &'a ChannelInfo,
    pub sequence: u32,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: &'a [u8],
    /// The message's chunk passed its CRC (or the file wrote it outside a chunk). `false` for a
    /// message salvaged from the cut last chunk of a truncated file: a complete record that
    /// decompressed cleanly, but that no checksum vouches for.
    pub verified: bool,
}

impl RawMessage<'_> {
    /// The one "stamp of a message" rule for raw messages: acquisition time = MCAP publish
    /// time, or log time when a writer left publish time at 0.
    pub fn stamp_ns(&self) -> u64 {
        if self.publish_time_ns != 0 {
            self.publish_time_ns
        } else {
            self.log_time_ns
        }
    }
}

/// An attachment, copied out of the file.
#[derive(Debug, Clone, PartialEq)]
pub struct AttachmentData {
    pub name: String,
    pub media_type: String,
    pub log_time_ns: u64,
    pub data: Vec<u8>,
}

/// How the file was read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ReadMode {
    Indexed,
    Linear,
}

/// A stretch of the file that could not be used.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Damage {
    /// Byte offset of the damaged record (or of the unreadable tail).
    pub offset: u64,
    /// Bytes skipped.
    pub length: u64,
    /// What the bytes were and why they were dropped.
    pub reason: String,
    /// Message time range the dropped chunk claimed, when its header was readable.
    pub message_time_range_ns: Option<(u64, u64)>,
}

/// What a read found besides the messages.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReadReport {
    pub mode: ReadMode,
    /// Footer and end magic were present.
    pub complete: bool,
    pub file_bytes: u64,
    pub profile: String,
    pub library: String,
    pub chunks_read: u64,
    pub messages_read: u64,
    /// Of `messages_read`, those salvaged from a truncated last chunk without a CRC check
    /// ([`RawMessage::verified`] `false`).
    pub unverified_messages: u64,
    /// Messages whose channel was never declared in what could be read.
    pub messages_without_channel: u64,
    /// A read in log-time order ([`read_file_in_log_time_order`]): the most messages held at
    /// once, waiting for their turn (0 for every other read, and then not serialised).
    #[serde(skip_serializing_if = "is_zero")]
    pub held_peak_messages: u64,
    pub damage: Vec<Damage>,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl ReadReport {
    /// True when nothing was dropped and the file ended properly.
    pub fn is_intact(&self) -> bool {
        self.complete && self.damage.is_empty() && self.messages_without_channel == 0
    }
}

/// Everything in a recording except the messages (which go to the visitor).
#[derive(Debug, Clone)]
pub struct Contents {
    pub channels: BTreeMap<u16, ChannelInfo>,
    /// Metadata records in file order: (name, map).
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    pub attachments: Vec<AttachmentData>,
    pub report: ReadReport,
}

impl Contents {
    /// The first Metadata record called `name`.
    pub fn metadata_named(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, m)| m)
    }
    pub fn attachment_named(&self, name: &str) -> Option<&AttachmentData> {
        self.attachments.iter().find(|a| a.name == name)
    }
}

/// Memory-map `path` and read it. The map is read-only; a file being appended to by a running
/// recorder is read up to its length at the time of the call.
///
/// Each chunk's pages are handed back (`MADV_DONTNEED`) once its messages have been visited,
/// so the resident memory of a read is about one chunk (plus its decompressed copy and what
/// `visit` keeps), not the file's size.
pub fn read_file(path: &Path, visit: impl FnMut(RawMessage<'_>)) -> Result<Contents> {
    read_file_with(path, true, false, visit)
}

/// [`read_file`], handing the messages out in log-time order (equal times in the order of
/// their chunks' first message times, then in file order).
///
/// A recording with a usable summary is merged chunk by chunk: messages are held until no
/// chunk still to come can hold an earlier one (by the chunk index's start times), so the
/// memory held is about the chunks whose time ranges overlap (one, for a recording of one
/// compression), not the file. A recording read linearly (no usable summary: a cut or
/// damaged file) has no chunk times to go by, so its messages are all held and handed out
/// at the end. A chunk whose messages lie before the start time its index claims is handed
/// out late, not lost.
pub fn read_file_in_log_time_order(
    path: &Path,
    visit: impl FnMut(RawMessage<'_>),
) -> Result<Contents> {
    read_file_with(path, true, true, visit)
}

/// [`read_file`] without the messages: channels, metadata, attachments and the report, from
/// the summary when the file has a usable one (no chunk is decompressed then), else from a
/// linear scan of the whole file.
pub fn read_file_summary(path: &Path) -> Result<Contents> {
    read_file_with(path, false, false, |_| {})
}

fn read_file_with(
    path: &Path,
    messages: bool,
    ordered: bool,
    visit: impl FnMut(RawMessage<'_>),
) -> Result<Contents> {
    let file = std::fs::File::open(path).map_err(|e| IngestError::io(path, e))?;
    let len = file.metadata().map_err(|e| IngestError::io(path, e))?.len();
    if len == 0 {
        return Err(IngestError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    // SAFETY: the map is only read. fieldcal never truncates a recording in place; another
    // program truncating the file while we read it would fault, which we accept as for any
    // memory-mapped reader (the mcap tools do the same).
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| IngestError::io(path, e))?;
    let release = |offset: usize, len: usize| {
        #[cfg(unix)]
        // SAFETY: the map is a shared read-only mapping of a file: dropping its pages only
        // means a later access reads them from the page cache (or the file) again; nothing
        // is lost or zeroed (that happens to private mappings only). Called after the
        // chunk's messages were visited: no slice of it is in use.
        unsafe {
            let _ = map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, offset, len);
        }
        #[cfg(not(unix))]
        let _ = (offset, len);
    };
    read_bytes_releasing(&map, messages, ordered, visit, Some(&release)).map_err(|e| match e {
        IngestError::NotMcap { .. } => IngestError::NotMcap {
            path: path.to_path_buf(),
        },
        IngestError::McapWrite(source) => IngestError::Mcap {
            path: path.to_path_buf(),
            source,
        },
        other => other,
    })
}

/// Read a whole recording from memory. Fails only when the bytes are not MCAP at all; any
/// damage after the start magic is reported in [`ReadReport::damage`].
pub fn read_bytes(buf: &[u8], visit: impl FnMut(RawMessage<'_>)) -> Result<Contents> {
    read_bytes_releasing(buf, true, false, visit, None)
}

/// [`read_bytes`], calling `release(offset, length)` for each chunk record once its messages
/// have been visited.
fn read_bytes_releasing<'b>(
    buf: &'b [u8],
    messages: bool,
    ordered: bool,
    visit: impl FnMut(RawMessage<'_>),
    release: Option<&'b dyn Fn(usize, usize)>,
) -> Result<Contents> {
    if buf.len() < MAGIC.len() || &buf[..MAGIC.len()] != MAGIC {
        return Err(IngestError::NotMcap {
            path: Default::default(),
        });
    }
    let mut reader = Reader::new(buf, visit);
    reader.release = release;
    reader.messages = messages;
    if ordered {
        reader.held = Some(std::collections::BinaryHeap::new());
    }
    match summary_crc_ok(buf).then(|| mcap::Summary::read(buf)) {
        Some(Ok(Some(summary))) if summary_usable(&summary) => {
            match index_outside_file(&summary, buf.len()) {
                None => reader.indexed(&summary),
                // A summary that is not CRC-checked (CRC 0) can claim anything. The mcap crate's
                // index readers add offset + length unchecked and slice with it, so such a summary
                // is not used at all: the records it points at are found by the scan instead.
                Some(why) => {
                    reader.linear();
                    let (start, len) = summary_section(buf);
                    reader.damage(
                        start,
                        len,
                        format!("summary not used, {why}; read linearly"),
                        None,
                    );
                }
            }
        }
        _ => reader.linear(),
    }
    reader.hand_out_held(u64::MAX);
    Ok(reader.finish())
}

/// `offset .. offset + length` when that lies inside a file of `file_len` bytes; `None` when it
/// overflows or runs past the end.
fn span(offset: u64, length: u64, file_len: usize) -> Option<std::ops::Range<usize>> {
    let end = offset.checked_add(length)?;
    if end > file_len as u64 {
        return None;
    }
    Some(usize::try_from(offset).ok()?..usize::try_from(end).ok()?)
}

/// [`index_outside_file`] for a file whose length may not fit a `usize`.
fn index_outside_file_len(summary: &mcap::Summary, file_len: u64) -> Option<String> {
    match usize::try_from(file_len) {
        Ok(n) => index_outside_file(summary, n),
        Err(_) => Some(format!("a file of {file_len} bytes")),
    }
}

/// The first chunk, metadata or attachment index of `summary` that points outside the file,
/// described.
fn index_outside_file(summary: &mcap::Summary, file_len: usize) -> Option<String> {
    let outside = |what: &str, offset: u64, length: u64| {
        span(offset, length, file_len)
            .is_none()
            .then(|| format!("{what} points outside the file (offset {offset}, length {length}, file {file_len} bytes)"))
    };
    summary
        .chunk_indexes
        .iter()
        .find_map(|c| outside("chunk index", c.chunk_start_offset, c.chunk_length))
        .or_else(|| {
            summary
                .metadata_indexes
                .iter()
                .find_map(|m| outside(&format!("metadata index `{}`", m.name), m.offset, m.length))
        })
        .or_else(|| {
            summary.attachment_indexes.iter().find_map(|a| {
                outside(
                    &format!("attachment index `{}`", a.name),
                    a.offset,
                    a.length,
                )
            })
        })
}

/// Offset and length of the summary section (only called once [`summary_crc_ok`] has checked
/// the footer's summary_start).
fn summary_section(buf: &[u8]) -> (usize, usize) {
    let f = buf.len() - MAGIC.len() - (1 + 8 + 8 + 8 + 4);
    let start = le_u64(&buf[f + 9..]) as usize;
    (start, f.saturating_sub(start))
}

/// Footer record: op u8 | len u64 | summary_start u64 | summary_offset_start u64 | crc u32.
const FOOTER: usize = 1 + 8 + 8 + 8 + 4;

/// Footer present and its summary CRC (when written) matches: the index can be trusted.
fn summary_crc_ok(buf: &[u8]) -> bool {
    summary_crc_ok_at(buf, 0, buf.len() as u64) == Some(true)
}

/// [`summary_crc_ok`] on the last bytes of a file: `win` holds the file's bytes from offset
/// `at` to its end (`file_len`). `None` when the summary starts before `at` (read more).
fn summary_crc_ok_at(win: &[u8], at: u64, file_len: u64) -> Option<bool> {
    if file_len < (MAGIC.len() * 2 + FOOTER) as u64
        || win.len() < MAGIC.len() + FOOTER
        || &win[win.len() - MAGIC.len()..] != MAGIC
    {
        return Some(false);
    }
    let f = win.len() - MAGIC.len() - FOOTER;
    if win[f] != op::FOOTER {
        return Some(false);
    }
    let footer_at = at + f as u64;
    let summary_start = le_u64(&win[f + 9..]);
    let crc = u32::from_le_bytes(win[f + 25..f + 29].try_into().expect("4 bytes"));
    if summary_start == 0 || summary_start > footer_at {
        return Some(summary_start == 0); // no summary section: nothing to trust or distrust
    }
    if summary_start < at {
        return None;
    }
    let from = (summary_start - at) as usize;
    Some(crc == 0 || crc32fast::hash(&win[from..f + 25]) == crc)
}

/// A summary we can read messages through: it indexes chunks, or the file has no messages.
fn summary_usable(summary: &mcap::Summary) -> bool {
    let messages = summary.stats.as_ref().map(|s| s.message_count).unwrap_or(0);
    !summary.chunk_indexes.is_empty() || (summary.stats.is_some() && messages == 0)
}

struct Reader<'b, F> {
    buf: &'b [u8],
    visit: F,
    schemas: BTreeMap<u16, (String, String)>,
    contents: Contents,
    /// Reused decompression buffer.
    scratch: Vec<u8>,
    /// Called with (offset, length) of each chunk record once its messages are handed out.
    release: Option<&'b dyn Fn(usize, usize)>,
    /// Hand out messages; `false`: an indexed read takes only what the summary points at.
    messages: bool,
    /// Messages held to be handed out in log-time order ([`read_file_in_log_time_order`]);
    /// `None`: each is handed out as it is read.
    held: Option<std::collections::BinaryHeap<Held>>,
    /// Messages held so far (the tie-break that keeps equal log times in read order).
    held_count: u64,
}

/// A message copied out of its chunk, waiting for its turn in log-time order.
struct Held {
    log_time_ns: u64,
    order: u64,
    channel_id: u16,
    sequence: u32,
    publish_time_ns: u64,
    verified: bool,
    data: Vec<u8>,
}

impl Held {
    fn key(&self) -> (u64, u64) {
        (self.log_time_ns, self.order)
    }
}

impl PartialEq for Held {
    fn eq(&self, other: &Self) -> bool {
        self.key() == other.key()
    }
}

impl Eq for Held {}

impl PartialOrd for Held {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Held {
    /// Reversed, so that `BinaryHeap` (a max-heap) pops the earliest message first.
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        other.key().cmp(&self.key())
    }
}

fn le_u64(b: &[u8]) -> u64 {
    u64::from_le_bytes(b[..8].try_into().expect("8 bytes"))
}

impl<'b, F: FnMut(RawMessage<'_>)> Reader<'b, F> {
    fn new(buf: &'b [u8], visit: F) -> Self {
        Reader {
            buf,
            visit,
            schemas: BTreeMap::new(),
            contents: Contents {
                channels: BTreeMap::new(),
                metadata: Vec::new(),
                attachments: Vec::new(),
                report: ReadReport {
                    mode: ReadMode::Linear,
                    complete: false,
                    file_bytes: buf.len() as u64,
                    profile: String::new(),
                    library: String::new(),
                    chunks_read: 0,
                    messages_read: 0,
                    unverified_messages: 0,
                    messages_without_channel: 0,
                    held_peak_messages: 0,
                    damage: Vec::new(),
                },
            },
            scratch: Vec::new(),
            release: None,
            messages: true,
            held: None,
            held_count: 0,
        }
    }

    /// Hand out the held messages logged at or before `upto_ns`, the earliest first.
    fn hand_out_held(&mut self, upto_ns: u64) {
        let Some(held) = self.held.as_mut() else {
            return;
        };
        while held.peek().is_some_and(|h| h.log_time_ns <= upto_ns) {
            let h = held.pop().expect("peeked");
            // Held only when its channel was known; channels are never removed.
            if let Some(channel) = self.contents.channels.get(&h.channel_id) {
                (self.visit)(RawMessage {
                    channel,
                    sequence: h.sequence,
                    log_time_ns: h.log_time_ns,
                    publish_time_ns: h.publish_time_ns,
                    data: &h.data,
                    verified: h.verified,
                });
            }
        }
    }

    fn finish(self) -> Contents {
        self.contents
    }

    fn damage(&mut self, offset: usize, length: usize, reason: String, range: Option<(u64, u64)>) {
        self.contents.report.damage.push(Damage {
            offset: offset as u64,
            length: length as u64,
            reason,
            message_time_range_ns: range,
        });
    }

    fn indexed(&mut self, summary: &mcap::Summary) {
        self.contents.report.mode = ReadMode::Indexed;
        self.contents.report.complete = true;
        if let Some(Record::Header(h)) = self
            .record_at(MAGIC.len())
            .and_then(|(op, body)| mcap::parse_record(op, body).ok())
        {
            self.contents.report.profile = h.profile;
            self.contents.report.library = h.library;
        }
        self.channels_from(summary);
        // read_bytes has checked every index against the file; check again here anyway, since
        // mcap::read::{metadata, attachment} panic on an index that does not fit.
        for idx in &summary.metadata_indexes {
            if span(idx.offset, idx.length, self.buf.len()).is_none() {
                self.damage(
                    idx.offset as usize,
                    idx.length as usize,
                    format!("metadata `{}`: index points outside the file", idx.name),
                    None,
                );
                continue;
            }
            let read = mcap::read::metadata(self.buf, idx);
            self.take_metadata(idx, read);
        }
        for idx in &summary.attachment_indexes {
            if span(idx.offset, idx.length, self.buf.len()).is_none() {
                self.damage(
                    idx.offset as usize,
                    idx.length as usize,
                    format!("attachment `{}`: index points outside the file", idx.name),
                    None,
                );
                continue;
            }
            let read = mcap::read::attachment(self.buf, idx);
            self.take_attachment(idx, read);
        }
        if !self.messages {
            return;
        }
        let chunks = sorted_chunks(summary);
        // Chunks are decompressed and checked on a second thread, one ahead of the one whose
        // messages are handed out here (the visitor stays on this thread).
        let buf = self.buf;
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<ChunkJob<'b>>(1);
        let (spare_tx, spare_rx) = std::sync::mpsc::channel::<Vec<u8>>();
        std::thread::scope(|scope| {
            scope.spawn(move || {
                for idx in chunks {
                    let start = idx.chunk_start_offset as usize;
                    let job = match record_at(buf, start) {
                        Some((op::CHUNK, body)) => {
                            let scratch = spare_rx.try_recv().unwrap_or_default();
                            ChunkJob::Chunk {
                                start,
                                first_ns: idx.message_start_time,
                                body,
                                prepared: prepare_chunk(body, scratch),
                            }
                        }
                        _ => ChunkJob::Missing {
                            start,
                            length: idx.chunk_length as usize,
                            range: (idx.message_start_time, idx.message_end_time),
                        },
                    };
                    if ready_tx.send(job).is_err() {
                        return;
                    }
                }
            });
            for job in ready_rx {
                match job {
                    ChunkJob::Chunk {
                        start,
                        first_ns,
                        body,
                        prepared,
                    } => {
                        // No chunk from here on holds a message logged before `first_ns`, and
                        // this one's messages at `first_ns` were read after those held.
                        self.hand_out_held(first_ns);
                        let _ = spare_tx.send(self.hand_out(start, body.len(), prepared));
                        if let Some(release) = self.release {
                            release(start, body.len() + 9);
                        }
                    }
                    ChunkJob::Missing {
                        start,
                        length,
                        range,
                    } => self.missing_chunk(start, length, range),
                }
            }
        });
    }

    fn missing_chunk(&mut self, start: usize, length: usize, range: (u64, u64)) {
        self.damage(
            start,
            length,
            "chunk index points at no chunk record".into(),
            Some(range),
        )
    }

    fn take_metadata(
        &mut self,
        idx: &mcap::records::MetadataIndex,
        read: mcap::McapResult<mcap::records::Metadata>,
    ) {
        match read {
            Ok(m) => self.contents.metadata.push((m.name, m.metadata)),
            Err(e) => self.damage(
                idx.offset as usize,
                idx.length as usize,
                format!("metadata `{}`: {e}", idx.name),
                None,
            ),
        }
    }

    fn take_attachment(
        &mut self,
        idx: &mcap::records::AttachmentIndex,
        read: mcap::McapResult<mcap::Attachment<'_>>,
    ) {
        match read {
            Ok(a) => self.contents.attachments.push(AttachmentData {
                name: a.name,
                media_type: a.media_type,
                log_time_ns: a.log_time,
                data: a.data.into_owned(),
            }),
            Err(e) => self.damage(
                idx.offset as usize,
                idx.length as usize,
                format!("attachment `{}`: {e}", idx.name),
                None,
            ),
        }
    }

    /// The channels (with their schemas' names) the summary declares.
    fn channels_from(&mut self, summary: &mcap::Summary) {
        for ch in summary.channels.values() {
            let (type_name, schema_encoding) = ch
                .schema
                .as_ref()
                .map(|s| (s.name.clone(), s.encoding.clone()))
                .unwrap_or_default();
            self.contents.channels.insert(
                ch.id,
                ChannelInfo {
                    id: ch.id,
                    topic: ch.topic.clone(),
                    type_name,
                    schema_encoding,
                    message_encoding: ch.message_encoding.clone(),
                },
            );
        }
    }

    /// The (opcode, body) of the record starting at `pos`, if it fits in the file.
    fn record_at(&self, pos: usize) -> Option<(u8, &'b [u8])> {
        record_at(self.buf, pos)
    }

    fn linear(&mut self) {
        self.contents.report.mode = ReadMode::Linear;
        let buf = self.buf;
        let mut pos = MAGIC.len();
        while pos < buf.len() {
            if buf.len() - pos < 9 {
                self.damage(
                    pos,
                    buf.len() - pos,
                    "file ends inside a record header (truncated)".into(),
                    None,
                );
                break;
            }
            let opcode = buf[pos];
            let Some((_, body)) = self.record_at(pos) else {
                let claimed = le_u64(&buf[pos + 1..]);
                // A truncated last record, or a damaged length: look for the next intact chunk.
                match self.resync(pos + 1) {
                    Some(next) => {
                        self.damage(pos, next - pos, format!("record (op 0x{opcode:02x}) claims {claimed} bytes; skipped to the next intact chunk"), None);
                        pos = next;
                        continue;
                    }
                    None => {
                        let range = (opcode == op::CHUNK && buf.len() - pos >= 9 + 16)
                            .then(|| (le_u64(&buf[pos + 9..]), le_u64(&buf[pos + 17..])));
                        let left = buf.len() - pos - 9;
                        let reason = if opcode == op::CHUNK {
                            let salvage = self.salvage_cut_chunk(&buf[pos + 9..]);
                            format!("chunk (op 0x{opcode:02x}) runs past the end of the file (truncated): claims {claimed} bytes, {left} left; {salvage}")
                        } else {
                            format!("record (op 0x{opcode:02x}) runs past the end of the file (truncated): claims {claimed} bytes, {left} left")
                        };
                        self.damage(pos, buf.len() - pos, reason, range);
                        break;
                    }
                }
            };
            let next = pos + 9 + body.len();
            match opcode {
                op::FOOTER => {
                    self.contents.report.complete =
                        buf.len() >= next + MAGIC.len() && &buf[next..next + MAGIC.len()] == MAGIC;
                    break;
                }
                op::CHUNK => self.chunk(pos, body),
                _ => self.plain_record(pos, opcode, body),
            }
            pos = next;
        }
    }

    /// Next offset after `from` where an intact chunk record starts. Only a chunk with a real
    /// CRC that matches counts: bytes inside another chunk (zeros, say) can look like a chunk
    /// whose CRC is 0, "not checked".
    fn resync(&mut self, from: usize) -> Option<usize> {
        let buf = self.buf;
        (from..buf.len().saturating_sub(9)).find(|&p| {
            buf[p] == op::CHUNK
                && self.record_at(p).is_some_and(|(_, body)| matches!(mcap::parse_record(op::CHUNK, body), Ok(Record::Chunk { header, data }) if header.uncompressed_crc != 0 && chunk_crc_ok(&header, &data)))
        })
    }

    /// Records outside chunks: header, schema, channel, message, metadata, attachment.
    fn plain_record(&mut self, pos: usize, opcode: u8, body: &'b [u8]) {
        match mcap::parse_record(opcode, body) {
            Ok(Record::Header(h)) => {
                self.contents.report.profile = h.profile;
                self.contents.report.library = h.library;
            }
            Ok(Record::Metadata(m)) => self.contents.metadata.push((m.name, m.metadata)),
            Ok(Record::Attachment { header, data, crc }) => {
                let calc = crc32fast::hash(&body[..body.len().saturating_sub(4)]);
                if crc != 0 && crc != calc {
                    self.damage(
                        pos,
                        body.len() + 9,
                        format!("attachment `{}`: CRC mismatch", header.name),
                        None,
                    );
                } else {
                    self.contents.attachments.push(AttachmentData {
                        name: header.name,
                        media_type: header.media_type,
                        log_time_ns: header.log_time,
                        data: data.into_owned(),
                    });
                }
            }
            Ok(record) => self.inner_record(record),
            Err(e) => self.damage(
                pos,
                body.len() + 9,
                format!("record op 0x{opcode:02x} does not parse: {e}"),
                None,
            ),
        }
    }

    /// Schemas, channels and messages, inside or outside chunks.
    fn inner_record(&mut self, record: Record<'_>) {
        match record {
            Record::Schema { header, .. } => {
                self.schemas
                    .insert(header.id, (header.name, header.encoding));
            }
            Record::Channel(c) => {
                let (type_name, schema_encoding) =
                    self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                self.contents.channels.insert(
                    c.id,
                    ChannelInfo {
                        id: c.id,
                        topic: c.topic,
                        type_name,
                        schema_encoding,
                        message_encoding: c.message_encoding,
                    },
                );
            }
            Record::Message { header, data } => self.emit(header, &data, true),
            _ => {}
        }
    }

    fn emit(&mut self, header: mcap::records::MessageHeader, data: &[u8], verified: bool) {
        match self.contents.channels.get(&header.channel_id) {
            Some(_) if self.held.is_some() => {
                self.contents.report.messages_read += 1;
                self.contents.report.unverified_messages += u64::from(!verified);
                let order = self.held_count;
                self.held_count += 1;
                let held = self.held.as_mut().expect("checked");
                held.push(Held {
                    log_time_ns: header.log_time,
                    order,
                    channel_id: header.channel_id,
                    sequence: header.sequence,
                    publish_time_ns: header.publish_time,
                    verified,
                    data: data.to_vec(),
                });
                let peak = &mut self.contents.report.held_peak_messages;
                *peak = (*peak).max(held.len() as u64);
            }
            Some(channel) => {
                self.contents.report.messages_read += 1;
                self.contents.report.unverified_messages += u64::from(!verified);
                (self.visit)(RawMessage {
                    channel,
                    sequence: header.sequence,
                    log_time_ns: header.log_time,
                    publish_time_ns: header.publish_time,
                    data,
                    verified,
                });
            }
            None => self.contents.report.messages_without_channel += 1,
        }
    }

    /// The cut last chunk of a truncated file (`body`: from the chunk's body to the end of the
    /// file): decode what its compressed stream holds and hand out every complete inner record,
    /// messages marked unverified. Says what was salvaged, for the damage entry.
    fn salvage_cut_chunk(&mut self, body: &[u8]) -> String {
        // Chunk body: start u64, end u64, uncompressed size u64, CRC u32, compression
        // (u32 length + bytes), records length u64, records.
        let Some(records_at) = body
            .get(28..32)
            .map(|b| 32 + u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize)
            .and_then(|c| c.checked_add(8))
            .filter(|&r| r <= body.len())
        else {
            return "0 complete messages salvaged (the chunk header is cut)".into();
        };
        let Ok(compression) = std::str::from_utf8(&body[32..records_at - 8]) else {
            return "0 complete messages salvaged (the compression name is not UTF-8)".into();
        };
        let claimed = le_u64(&body[16..]);
        let data = &body[records_at..];
        let cap = claimed.min(uncompressed_bound(data.len())) as usize;
        let mut scratch = std::mem::take(&mut self.scratch);
        let stopped = decompress_stream(compression, data, cap, &mut scratch).err();
        let mut messages = 0u64;
        // The complete records of the prefix; the one the cut went through is lost.
        for r in inner_records(&scratch).0 {
            match r {
                Record::Message { header, data } => {
                    messages += 1;
                    self.emit(header, &data, false);
                }
                r => self.inner_record(r),
            }
        }
        self.scratch = scratch;
        if messages > 0 {
            self.contents.report.chunks_read += 1;
        }
        let how = match stopped {
            Some(e) if messages == 0 => format!(" ({compression:?} stream: {e})"),
            _ => String::new(),
        };
        format!("{messages} complete messages salvaged from its {} bytes without a CRC check (RawMessage::verified = false), the rest lost{how}", data.len())
    }

    /// [`Reader::chunk_records`], then the chunk's bytes are released (see [`read_file`]).
    fn chunk(&mut self, pos: usize, body: &'b [u8]) {
        self.chunk_records(pos, body);
        if let Some(release) = self.release {
            release(pos, body.len() + 9);
        }
    }

    /// Decompress and check a whole chunk, then hand out its records. `pos` is the offset of
    /// the chunk record, `body` its body.
    fn chunk_records(&mut self, pos: usize, body: &'b [u8]) {
        let scratch = std::mem::take(&mut self.scratch);
        let prepared = prepare_chunk(body, scratch);
        self.scratch = self.hand_out(pos, body.len(), prepared);
    }

    /// Hand out the records of a chunk [`prepare_chunk`] checked (or report why it could not);
    /// returns the decompression buffer for reuse.
    fn hand_out(&mut self, pos: usize, body_len: usize, prepared: Prepared<'_>) -> Vec<u8> {
        let (records, range, scratch) = match prepared {
            Prepared::Ready {
                records,
                range,
                scratch,
            } => (records, range, scratch),
            Prepared::Damaged {
                reason,
                range,
                scratch,
            } => {
                self.damage(pos, body_len + 9, reason, range);
                return scratch;
            }
        };
        let records: &[u8] = match &records {
            ChunkRecords::Stored(r) => r,
            ChunkRecords::Decompressed => &scratch,
        };
        // Frame and parse every inner record before handing any out.
        let (parsed, p) = inner_records(records);
        if p != records.len() {
            let reason = format!(
                "chunk's inner records are damaged at byte {p} of {}",
                records.len()
            );
            drop(parsed);
            self.damage(pos, body_len + 9, reason, range);
            return scratch;
        }
        self.contents.report.chunks_read += 1;
        for r in parsed {
            self.inner_record(r);
        }
        scratch
    }
}

/// The summary's chunks in the order their messages are handed out: by first message time,
/// then by place in the file.
fn sorted_chunks(summary: &mcap::Summary) -> Vec<mcap::records::ChunkIndex> {
    let mut chunks = summary.chunk_indexes.clone();
    chunks.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
    chunks
}

/// Where a checked chunk's records are: in the file (stored uncompressed) or in the
/// decompression buffer that comes with them.
enum ChunkRecords<'b> {
    Stored(&'b [u8]),
    Decompressed,
}

/// A chunk after [`prepare_chunk`]: its records, decompressed and CRC-checked, or why they
/// cannot be used. The decompression buffer travels along for reuse.
enum Prepared<'b> {
    Ready {
        records: ChunkRecords<'b>,
        range: Option<(u64, u64)>,
        scratch: Vec<u8>,
    },
    Damaged {
        reason: String,
        range: Option<(u64, u64)>,
        scratch: Vec<u8>,
    },
}

/// What the decompression thread of an indexed read hands over, chunk by chunk.
enum ChunkJob<'b> {
    Chunk {
        start: usize,
        /// The chunk index's first message time.
        first_ns: u64,
        body: &'b [u8],
        prepared: Prepared<'b>,
    },
    Missing {
        start: usize,
        length: usize,
        range: (u64, u64),
    },
}

/// Parse, decompress (into `scratch`) and CRC-check one chunk record's body. Pure: indexed
/// reads run it on a second thread, a chunk ahead of the one being handed out.
fn prepare_chunk(body: &[u8], mut scratch: Vec<u8>) -> Prepared<'_> {
    let (header, data) = match mcap::parse_record(op::CHUNK, body) {
        Ok(Record::Chunk { header, data }) => (header, data),
        Ok(_) => unreachable!("parse_record(CHUNK) yields a chunk"),
        Err(e) => {
            return Prepared::Damaged {
                reason: format!("chunk header does not parse: {e}"),
                range: None,
                scratch,
            }
        }
    };
    let range = Some((header.message_start_time, header.message_end_time));
    let damaged = |reason: String, scratch: Vec<u8>| Prepared::Damaged {
        reason,
        range,
        scratch,
    };
    if header.uncompressed_size > uncompressed_bound(data.len()) {
        return damaged(
            format!(
                "chunk claims {} uncompressed bytes for {} compressed (at most {} believed)",
                header.uncompressed_size,
                data.len(),
                uncompressed_bound(data.len())
            ),
            scratch,
        );
    }
    // Stored records are used where they lie in the file (the mcap crate borrows a chunk's
    // data from the buffer it parses; a copy it owned would go through `scratch`).
    let records = match (header.compression.is_empty(), data) {
        (true, std::borrow::Cow::Borrowed(d)) => ChunkRecords::Stored(d),
        (true, std::borrow::Cow::Owned(d)) => {
            scratch.clear();
            scratch.extend_from_slice(&d);
            ChunkRecords::Decompressed
        }
        (false, d) => {
            let size = header.uncompressed_size as usize;
            if let Err(reason) = decompress_chunk(&header.compression, &d, size, &mut scratch) {
                return damaged(reason, scratch);
            }
            ChunkRecords::Decompressed
        }
    };
    let bytes: &[u8] = match &records {
        ChunkRecords::Stored(d) => d,
        ChunkRecords::Decompressed => &scratch,
    };
    if header.uncompressed_crc != 0 && crc32fast::hash(bytes) != header.uncompressed_crc {
        return damaged("chunk CRC mismatch".into(), scratch);
    }
    Prepared::Ready {
        records,
        range,
        scratch,
    }
}

/// The (opcode, body) of the record starting at `pos` of `buf`, if it fits.
fn record_at(buf: &[u8], pos: usize) -> Option<(u8, &[u8])> {
    if pos.checked_add(9)? > buf.len() {
        return None;
    }
    let len = le_u64(&buf[pos + 1..]);
    let end = (pos as u64 + 9).checked_add(len)?;
    if end > buf.len() as u64 {
        return None;
    }
    Some((buf[pos], &buf[pos + 9..end as usize]))
}

/// The records framed in a chunk's decompressed bytes, in order, up to the first that is
/// incomplete or does not parse; with the offset where they stop (`records.len()` when all
/// are whole).
fn inner_records(records: &[u8]) -> (Vec<Record<'_>>, usize) {
    let mut parsed = Vec::new();
    let mut p = 0usize;
    while records.len() - p >= 9 {
        let len = le_u64(&records[p + 1..]) as usize;
        let Some(end) = (p + 9).checked_add(len).filter(|&e| e <= records.len()) else {
            break;
        };
        match mcap::parse_record(records[p], &records[p + 9..end]) {
            Ok(r) => parsed.push(r),
            Err(_) => break,
        }
        p = end;
    }
    (parsed, p)
}

fn chunk_crc_ok(header: &mcap::records::ChunkHeader, data: &[u8]) -> bool {
    if header.uncompressed_size > uncompressed_bound(data.len()) {
        return false;
    }
    let crc_ok = |records: &[u8]| {
        header.uncompressed_crc == 0 || crc32fast::hash(records) == header.uncompressed_crc
    };
    if header.compression.is_empty() {
        return crc_ok(data);
    }
    let mut out = Vec::new();
    decompress_chunk(
        &header.compression,
        data,
        header.uncompressed_size as usize,
        &mut out,
    )
    .is_ok()
        && crc_ok(&out)
}

/// Decompress a whole chunk's records into `out`; they must come to exactly `size` bytes
/// (the header's claim, already bounded). The error says why not, for the damage entry.
fn decompress_chunk(
    compression: &str,
    data: &[u8],
    size: usize,
    out: &mut Vec<u8>,
) -> std::result::Result<(), String> {
    let got = if compression == "zstd" {
        // One call into a buffer of the claimed size: the fast path for our own chunks.
        out.clear();
        out.resize(size, 0);
        let n =
            zstd_decompress(data, out).map_err(|e| format!("chunk does not decompress: {e}"))?;
        out.truncate(n);
        n
    } else {
        decompress_stream(compression, data, size, out)
            .map_err(|e| format!("chunk does not decompress: {e}"))?;
        out.len()
    };
    if got != size {
        return Err(format!(
            "chunk decompressed to {got} bytes, header says {size}"
        ));
    }
    Ok(())
}

/// Decode the compressed records `data` into `out`: at most `cap` bytes, plus one to tell a
/// stream that holds more than claimed. A stream that is cut short leaves the prefix it held in
/// `out` and says what stopped it.
fn decompress_stream(
    compression: &str,
    data: &[u8],
    cap: usize,
    out: &mut Vec<u8>,
) -> std::result::Result<(), String> {
    use std::io::Read;
    out.clear();
    let limit = cap as u64 + 1;
    let done = match compression {
        "" => {
            out.extend_from_slice(&data[..data.len().min(cap + 1)]);
            return Ok(());
        }
        "zstd" => zstd::stream::read::Decoder::with_buffer(data)
            .and_then(|d| d.take(limit).read_to_end(out)),
        "lz4" => lz4::Decoder::new(data).and_then(|d| d.take(limit).read_to_end(out)),
        other => {
            return Err(format!(
                "chunk compression `{other}` is not supported (zstd, lz4 or none)"
            ))
        }
    };
    done.map(|_| ()).map_err(|e| e.to_string())
}

fn zstd_decompress(src: &[u8], dst: &mut [u8]) -> std::io::Result<usize> {
    zstd::bulk::decompress_to_buffer(src, dst)
}

/// A recording read by byte ranges, as from an object store: its length, and any range of it.
/// [`read_ranged`] reads through one; the service implements it over S3.
pub trait RangeSource: Send + Sync {
    /// Where the recording is, for messages (`s3://bucket/key`).
    fn name(&self) -> String;
    /// The recording's length in bytes.
    fn size_bytes(&self) -> std::io::Result<u64>;
    /// `len` bytes from `offset` (the range lies inside the recording).
    fn read_range(&self, offset: u64, len: u64) -> std::io::Result<Vec<u8>>;
}

/// The last bytes of a recording fetched first by [`read_ranged`]: the footer and, in one
/// request for most recordings, the whole summary.
const RANGED_TAIL: u64 = 64 << 10;
/// The first bytes fetched: the magic and the header record.
const RANGED_HEAD: u64 = 4 << 10;

/// Read a recording through `src` as [`read_file`] reads a file, with the same results, but
/// by ranges: the footer and summary first (one request from the end, a second if the summary
/// is larger), then the records the summary points at: metadata, attachments and, when
/// `messages`, each chunk, fetched on a second thread ahead of the one being handed out.
/// At most three chunks are held at a time (handed out, waiting, being fetched).
/// `messages = false` fetches no chunk at all.
///
/// A recording whose summary cannot be used (no footer or no summary, a CRC mismatch, an index
/// that points outside it, no chunk index) is copied whole to a temporary file and read from
/// there as [`read_file`] reads it.
pub fn read_ranged(
    src: &dyn RangeSource,
    messages: bool,
    visit: impl FnMut(RawMessage<'_>),
) -> Result<Contents> {
    let name = std::path::PathBuf::from(src.name());
    let io = |e: std::io::Error| IngestError::io(&name, e);
    let not_mcap = || IngestError::NotMcap { path: name.clone() };
    let len = src.size_bytes().map_err(io)?;
    if len < MAGIC.len() as u64 {
        return Err(not_mcap());
    }
    let head = src.read_range(0, len.min(RANGED_HEAD)).map_err(io)?;
    if &head[..MAGIC.len()] != MAGIC {
        return Err(not_mcap());
    }
    let mut at = len.saturating_sub(RANGED_TAIL);
    let mut tail = src.read_range(at, len - at).map_err(io)?;
    let mut crc_ok = summary_crc_ok_at(&tail, at, len);
    if crc_ok.is_none() {
        // The summary starts before the tail: fetch the rest of it.
        let f = tail.len() - MAGIC.len() - FOOTER;
        let summary_start = le_u64(&tail[f + 9..]);
        let mut more = src
            .read_range(summary_start, at - summary_start)
            .map_err(io)?;
        more.extend_from_slice(&tail);
        (tail, at) = (more, summary_start);
        crc_ok = summary_crc_ok_at(&tail, at, len);
    }
    let summary = match crc_ok {
        Some(true) => summary_in_window(&tail, at, len),
        _ => None,
    };
    let summary = summary.filter(|s| summary_usable(s) && index_outside_file_len(s, len).is_none());
    let Some(summary) = summary else {
        return read_whole(src, &name, len, messages, visit);
    };
    drop(tail);
    let mut reader = Reader::new(&[], visit);
    reader.contents.report.mode = ReadMode::Indexed;
    reader.contents.report.complete = true;
    reader.contents.report.file_bytes = len;
    // The header record: (opcode, body), from the first bytes, or fetched when it is longer.
    let header = match record_at(&head, MAGIC.len()) {
        Some((opcode, body)) => Some((opcode, body.to_vec())),
        None if head.len() >= MAGIC.len() + 9 => {
            let claimed = le_u64(&head[MAGIC.len() + 1..]);
            let from = MAGIC.len() as u64 + 9;
            // A header record (a profile and a library name) is small; anything else is not
            // fetched.
            let header = head[MAGIC.len()] == op::HEADER && claimed <= 1 << 20;
            match header && from.checked_add(claimed).is_some_and(|end| end <= len) {
                true => Some((op::HEADER, src.read_range(from, claimed).map_err(io)?)),
                false => None,
            }
        }
        None => None,
    };
    if let Some((opcode, body)) = &header {
        if let Ok(Record::Header(h)) = mcap::parse_record(*opcode, body) {
            reader.contents.report.profile = h.profile;
            reader.contents.report.library = h.library;
        }
    }
    reader.channels_from(&summary);
    for idx in &summary.metadata_indexes {
        let bytes = src.read_range(idx.offset, idx.length).map_err(io)?;
        let here = mcap::records::MetadataIndex {
            offset: 0,
            ..idx.clone()
        };
        let read = mcap::read::metadata(&bytes, &here);
        reader.take_metadata(idx, read);
    }
    for idx in &summary.attachment_indexes {
        let bytes = src.read_range(idx.offset, idx.length).map_err(io)?;
        let here = mcap::records::AttachmentIndex {
            offset: 0,
            ..idx.clone()
        };
        let read = mcap::read::attachment(&bytes, &here);
        reader.take_attachment(idx, read);
    }
    if !messages {
        return Ok(reader.finish());
    }
    let chunks = sorted_chunks(&summary);
    let (ready_tx, ready_rx) =
        std::sync::mpsc::sync_channel::<(mcap::records::ChunkIndex, std::io::Result<Vec<u8>>)>(1);
    let failed = std::thread::scope(|scope| {
        scope.spawn(move || {
            for idx in chunks {
                let bytes = src.read_range(idx.chunk_start_offset, idx.chunk_length);
                let stop = bytes.is_err();
                if ready_tx.send((idx, bytes)).is_err() || stop {
                    return;
                }
            }
        });
        for (idx, bytes) in ready_rx {
            let start = idx.chunk_start_offset as usize;
            let mut bytes = match bytes {
                Ok(b) => b,
                Err(e) => return Some(e),
            };
            // A chunk record longer than its index says (a writer's mistake the file read
            // tolerates): fetch the rest, so both reads agree.
            if bytes.len() >= 9 && bytes[0] == op::CHUNK {
                let need = le_u64(&bytes[1..]).checked_add(9);
                let have = bytes.len() as u64;
                if let Some(need) = need.filter(|&n| {
                    n > have
                        && idx
                            .chunk_start_offset
                            .checked_add(n)
                            .is_some_and(|end| end <= len)
                }) {
                    match src.read_range(idx.chunk_start_offset + have, need - have) {
                        Ok(more) => bytes.extend_from_slice(&more),
                        Err(e) => return Some(e),
                    }
                }
            }
            match record_at(&bytes, 0) {
                Some((op::CHUNK, body)) => {
                    let scratch = std::mem::take(&mut reader.scratch);
                    let prepared = prepare_chunk(body, scratch);
                    reader.scratch = reader.hand_out(start, body.len(), prepared);
                }
                _ => reader.missing_chunk(
                    start,
                    idx.chunk_length as usize,
                    (idx.message_start_time, idx.message_end_time),
                ),
            }
        }
        None
    });
    match failed {
        Some(e) => Err(io(e)),
        None => Ok(reader.finish()),
    }
}

/// A recording whose summary cannot be used, read as a file: copied by ranges (8 MiB at a
/// time) to a temporary file, which is memory-mapped and scanned like any other, so memory
/// stays bounded by a chunk; removed afterwards.
fn read_whole(
    src: &dyn RangeSource,
    name: &Path,
    len: u64,
    messages: bool,
    visit: impl FnMut(RawMessage<'_>),
) -> Result<Contents> {
    use std::io::Write;
    static COPIES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    struct Removed(std::path::PathBuf);
    impl Drop for Removed {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
    let n = COPIES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = Removed(
        std::env::temp_dir().join(format!("fieldcal-ranged-{}-{n}.mcap", std::process::id())),
    );
    let io = |e: std::io::Error| IngestError::io(name, e);
    let local = |e: std::io::Error| IngestError::io(&tmp.0, e);
    let mut file = std::io::BufWriter::new(std::fs::File::create(&tmp.0).map_err(local)?);
    let mut at = 0;
    while at < len {
        let n = (len - at).min(8 << 20);
        file.write_all(&src.read_range(at, n).map_err(io)?)
            .map_err(local)?;
        at += n;
    }
    file.flush().map_err(local)?;
    drop(file);
    read_file_with(&tmp.0, messages, false, visit).map_err(|e| match e {
        IngestError::NotMcap { .. } => IngestError::NotMcap {
            path: name.to_path_buf(),
        },
        IngestError::Mcap { source, .. } => IngestError::Mcap {
            path: name.to_path_buf(),
            source,
        },
        IngestError::Io { source, .. } => IngestError::Io {
            path: name.to_path_buf(),
            source,
        },
        other => other,
    })
}

/// The summary of a file of `file_len` bytes whose last bytes, from offset `at`, are `win`;
/// `None` when it does not parse or needs bytes before `at`.
fn summary_in_window(win: &[u8], at: u64, file_len: u64) -> Option<mcap::Summary> {
    use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    let mut pos = file_len;
    let mut summary_reader =
        SummaryReader::new_with_options(SummaryReaderOptions::default().with_file_size(file_len));
    while let Some(event) = summary_reader.next_event() {
        match event.ok()? {
            SummaryReadEvent::ReadRequest(n) => {
                let from = usize::try_from(pos.checked_sub(at)?).ok()?;
                let have = win.len().saturating_sub(from).min(n);
                summary_reader.insert(n)[..have].copy_from_slice(&win[from..from + have]);
                summary_reader.notify_read(have);
                pos += have as u64;
            }
            SummaryReadEvent::SeekRequest(to) => {
                pos = match to {
                    std::io::SeekFrom::Start(p) => p,
                    std::io::SeekFrom::End(d) => file_len.checked_add_signed(d)?,
                    std::io::SeekFrom::Current(d) => pos.checked_add_signed(d)?,
                };
                if pos < at {
                    return None;
                }
                summary_reader.notify_seeked(pos);
            }
        }
    }
    summary_reader.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{Odometry, RosMessage, StringMsg};
    use crate::trial::{Environment, TrialKind, TrialMetadata};
    use crate::write::{TrialWriter, WriterOptions};
    use std::io::Cursor;

    /// A recording of `n` odometry messages, flushed (one chunk) every `per_chunk`.
    fn recording(n: u64, per_chunk: u64) -> Vec<u8> {
        recording_with(n, per_chunk, &WriterOptions::default())
    }

    fn recording_with(n: u64, per_chunk: u64, options: &WriterOptions) -> Vec<u8> {
        let mut w = TrialWriter::new(Cursor::new(Vec::new()), options).unwrap();
        w.write_trial_metadata(&TrialMetadata::new(
            TrialKind::new("odometry_runs").unwrap(),
            "r1",
            "t1",
            std::time::SystemTime::UNIX_EPOCH,
        ))
        .unwrap();
        w.write_environment(&Environment::square_box(1.8), 0)
            .unwrap();
        for i in 0..n {
            let mut o = Odometry::default();
            o.pose.pose.position.x = i as f64;
            w.write("/odom", 1000 + i, &o).unwrap();
            if (i + 1) % per_chunk == 0 {
                w.flush().unwrap();
            }
        }
        w.write("/trial/events", 5000, &StringMsg { data: "x".into() })
            .unwrap();
        w.finish().unwrap().into_inner()
    }

    fn xs(bytes: &[u8]) -> (Vec<u64>, Contents) {
        let (xs, c) = xs_verified(bytes);
        (xs.into_iter().map(|(x, _)| x).collect(), c)
    }

    /// The `/odom` x values with each message's `verified` flag.
    fn xs_verified(bytes: &[u8]) -> (Vec<(u64, bool)>, Contents) {
        let mut xs = Vec::new();
        let c = read_bytes(bytes, |m| {
            if m.channel.topic == "/odom" {
                let x = Odometry::from_cdr(m.data, "/odom")
                    .unwrap()
                    .pose
                    .pose
                    .position
                    .x as u64;
                xs.push((x, m.verified));
            }
        })
        .unwrap();
        (xs, c)
    }

    /// `bytes` (written with uncompressed chunks) up to its data end, every chunk re-written
    /// with lz4 frame compression, as other writers make them (no summary, no footer).
    fn with_lz4_chunks(bytes: &[u8]) -> Vec<u8> {
        use std::io::Write;
        let mut out = bytes[..MAGIC.len()].to_vec();
        let mut pos = MAGIC.len();
        while pos + 9 <= bytes.len() {
            let opcode = bytes[pos];
            let end = pos + 9 + le_u64(&bytes[pos + 1..]) as usize;
            if opcode == op::DATA_END {
                break;
            }
            if opcode != op::CHUNK {
                out.extend_from_slice(&bytes[pos..end]);
                pos = end;
                continue;
            }
            let body = &bytes[pos + 9..end];
            let name_len = u32::from_le_bytes(body[28..32].try_into().unwrap()) as usize;
            assert_eq!(name_len, 0, "the source chunks are uncompressed");
            let records = &body[32 + 8..];
            let mut enc = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
            enc.write_all(records).unwrap();
            let (packed, done) = enc.finish();
            done.unwrap();
            let mut chunk = body[..28].to_vec();
            chunk.extend_from_slice(&3u32.to_le_bytes());
            chunk.extend_from_slice(b"lz4");
            chunk.extend_from_slice(&(packed.len() as u64).to_le_bytes());
            chunk.extend_from_slice(&packed);
            out.push(op::CHUNK);
            out.extend_from_slice(&(chunk.len() as u64).to_le_bytes());
            out.extend_from_slice(&chunk);
            pos = end;
        }
        out
    }

    /// Cut `bytes` at `fraction` of its largest chunk's records and check what the read salvages.
    fn cut_last_chunk(bytes: &[u8], n: u64, fraction: f64) -> (u64, Contents) {
        let (full, _) = xs_verified(bytes);
        assert_eq!(full.len() as u64, n);
        assert!(full.iter().all(|&(_, v)| v), "an intact chunk is verified");
        // The chunk of the /odom messages (the largest; the trial events follow in their own).
        let last = {
            let (mut pos, mut best) = (MAGIC.len(), (0, 0));
            while pos + 9 <= bytes.len() && bytes[pos] != op::DATA_END {
                let len = le_u64(&bytes[pos + 1..]) as usize;
                if bytes[pos] == op::CHUNK && len > best.1 {
                    best = (pos, len);
                }
                pos += 9 + len;
            }
            best.0
        };
        let chunk_len = le_u64(&bytes[last + 1..]) as usize;
        let cut = last + 9 + (chunk_len as f64 * fraction) as usize;
        let (got, c) = xs_verified(&bytes[..cut]);
        assert_eq!(c.report.mode, ReadMode::Linear);
        let xs: Vec<u64> = got.iter().map(|&(x, _)| x).collect();
        assert_eq!(xs, (0..xs.len() as u64).collect::<Vec<_>>(), "not a prefix");
        let unverified = got.iter().filter(|&&(_, v)| !v).count() as u64;
        assert_eq!(c.report.unverified_messages, unverified);
        assert!(
            got.iter().skip_while(|&&(_, v)| v).all(|&(_, v)| !v),
            "the unverified messages are the tail"
        );
        let d = c.report.damage.last().expect("the cut is reported");
        assert!(
            d.reason
                .contains(&format!("{unverified} complete messages salvaged")),
            "{}",
            d.reason
        );
        (unverified, c)
    }

    /// Resident MB of this process's mappings of `path` (`/proc/self/smaps`): only that
    /// file's pages, whatever other tests of the process map meanwhile.
    fn resident_mb_of(path: &std::path::Path) -> f64 {
        let smaps = std::fs::read_to_string("/proc/self/smaps").unwrap();
        let name = path.to_str().unwrap();
        let mut ours = false;
        let mut kb = 0.0;
        for line in smaps.lines() {
            let first = line.split_whitespace().next().unwrap_or("");
            if first.contains('-') && !first.ends_with(':') {
                // A mapping's header: `start-end perms offset dev inode [path]`.
                ours = line.ends_with(name);
            } else if ours {
                if let Some(v) = line.strip_prefix("Rss:") {
                    kb += v
                        .trim()
                        .trim_end_matches("kB")
                        .trim()
                        .parse::<f64>()
                        .unwrap();
                }
            }
        }
        kb / 1024.0
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn a_file_is_read_with_about_one_chunk_of_it_resident() {
        use crate::msgs::{CompressedImage, Header};
        // 48 MB of camera frames in 4 MiB uncompressed chunks (the mapped pages are the
        // messages themselves: no decompressed copy).
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.mcap");
        let mut w = TrialWriter::create(&path, &WriterOptions::default()).unwrap();
        let frames = 192u64;
        for i in 0..frames {
            let img = CompressedImage {
                header: Header::new(1000 + i, "camera"),
                format: "jpeg".into(),
                data: vec![(i % 251) as u8; 256 << 10],
            };
            w.write("/camera/image/compressed", 1000 + i, &img).unwrap();
        }
        w.finish().unwrap();
        let file_mb = std::fs::metadata(&path).unwrap().len() as f64 / 1e6;
        let mut peak: f64 = 0.0;
        let mut seen = 0u64;
        let contents = read_file(&path, |m| {
            assert_eq!(m.data[m.data.len() - 1], (seen % 251) as u8);
            seen += 1;
            peak = peak.max(resident_mb_of(&path));
        })
        .unwrap();
        assert!(contents.report.is_intact(), "{:?}", contents.report);
        assert_eq!(seen, frames);
        assert!(file_mb > 48.0, "{file_mb} MB");
        // At most three 4 MiB chunks (the one visited, the next one ready, the one after it
        // being read ahead) plus the kernel's fault-around, far below the file's 48 MB
        // (without the release every page read stays mapped: the peak is the file's size).
        assert!(
            peak > 1.0 && peak < 16.0,
            "{peak:.1} MB of the {file_mb:.1} MB file resident at once"
        );
    }

    /// Every message of a read as (topic, log time, payload), in the order handed out.
    type Handed = Vec<(String, u64, Vec<u8>)>;

    fn handed(bytes: &[u8], ordered: bool) -> (Handed, Contents) {
        let mut out = Vec::new();
        let c = read_bytes_releasing(
            bytes,
            true,
            ordered,
            |m| out.push((m.channel.topic.clone(), m.log_time_ns, m.data.to_vec())),
            None,
        )
        .unwrap();
        (out, c)
    }

    /// What a log-time-ordered read must give: the plain read's messages, stably sorted by
    /// log time (equal times keep the order they were read in).
    fn stably_sorted(mut v: Handed) -> Handed {
        v.sort_by_key(|(_, t, _)| *t);
        v
    }

    #[test]
    fn a_log_time_ordered_read_merges_overlapping_chunks_and_holds_about_one_chunk() {
        use crate::msgs::{CompressedImage, Header};
        // Three compressions (zstd odometry, lz4 odometry, camera frames stored as they are)
        // in small chunks, so chunks of different compressions overlap in time, and log times
        // jittered by a seeded generator, so messages inside a chunk are out of order too.
        let mut options = WriterOptions {
            chunk_size_bytes: 4096,
            ..WriterOptions::default()
        };
        options.set_compression("/odom_lz4=lz4").unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mixed.mcap");
        let mut w = TrialWriter::create(&path, &options).unwrap();
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut jitter = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state % 40
        };
        for i in 0..1500u64 {
            let t = 1_000_000 + 10 * i;
            let mut o = Odometry::default();
            o.pose.pose.position.x = i as f64;
            w.write("/odom", t + jitter(), &o).unwrap();
            if i % 3 == 0 {
                w.write("/odom_lz4", t + jitter(), &o).unwrap();
            }
            if i % 5 == 0 {
                let img = CompressedImage {
                    header: Header::new(t, "camera"),
                    format: "jpeg".into(),
                    data: vec![(i % 251) as u8; 300],
                };
                w.write("/camera/image/compressed", t + jitter(), &img)
                    .unwrap();
            }
        }
        w.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();

        let (plain, plain_c) = handed(&bytes, false);
        assert_eq!(plain_c.report.mode, ReadMode::Indexed);
        assert!(
            plain_c.report.chunks_read > 30,
            "{}",
            plain_c.report.chunks_read
        );
        assert_eq!(plain.len(), 1500 + 500 + 300);
        let expected = stably_sorted(plain.clone());
        assert_ne!(
            plain, expected,
            "the recording must need reordering for this test"
        );

        // The public file read and the in-memory one agree, and give the plain read's
        // messages in log-time order.
        let mut ordered = Vec::new();
        let c = read_file_in_log_time_order(&path, |m| {
            ordered.push((m.channel.topic.clone(), m.log_time_ns, m.data.to_vec()))
        })
        .unwrap();
        assert!(c.report.is_intact(), "{:?}", c.report);
        assert_eq!(c.report.messages_read, plain.len() as u64);
        assert_eq!(ordered, expected);
        assert_eq!(handed(&bytes, true).0, expected);
        // Held: the chunks overlapping in time, far from the whole recording.
        let peak = c.report.held_peak_messages;
        assert!(
            peak > 0 && peak < 300,
            "{peak} of {} messages held at once",
            plain.len()
        );
        assert_eq!(plain_c.report.held_peak_messages, 0);

        // Read linearly (no footer, so no summary): everything is held, then handed out in
        // log-time order all the same.
        let cut = &bytes[..bytes.len() - 8];
        let (plain_cut, _) = handed(cut, false);
        let (ordered_cut, c) = handed(cut, true);
        assert_eq!(c.report.mode, ReadMode::Linear);
        assert_eq!(plain_cut.len(), plain.len());
        assert_eq!(ordered_cut, stably_sorted(plain_cut));
        assert_eq!(c.report.held_peak_messages, plain.len() as u64);
    }

    #[test]
    fn a_log_time_ordered_read_of_chunks_in_order_holds_one_chunk() {
        // 2000 odometry messages in order, 20 to a chunk: the ordered read is the plain read,
        // and holds one chunk's messages at a time.
        let bytes = recording(2000, 20);
        let (plain, _) = handed(&bytes, false);
        let (ordered, c) = handed(&bytes, true);
        assert_eq!(c.report.mode, ReadMode::Indexed);
        assert_eq!(ordered.len(), 2001);
        assert_eq!(ordered, plain);
        assert_eq!(c.report.held_peak_messages, 20);
    }

    #[test]
    fn cut_last_chunk_gives_up_its_complete_records_unverified() {
        let n = 3000; // one chunk of about 2 MB of odometry
        for (name, bytes) in [
            ("zstd", recording(n, n)),
            (
                "none",
                recording_with(
                    n,
                    n,
                    &WriterOptions::uniform(crate::write::ChunkCompression::None),
                ),
            ),
            (
                "lz4",
                with_lz4_chunks(&recording_with(
                    n,
                    n,
                    &WriterOptions::uniform(crate::write::ChunkCompression::None),
                )),
            ),
        ] {
            let (half, _) = cut_last_chunk(&bytes, n, 0.5);
            let (most, _) = cut_last_chunk(&bytes, n, 0.9);
            // Roughly proportional (stream blocks are 64–128 KiB of a ~2 MB chunk).
            assert!(
                half > n / 4 && half < n * 3 / 4,
                "{name}: {half} of {n} salvaged at half"
            );
            assert!(most > half && most < n, "{name}: {most} of {n} at 90 %");
            // A cut inside the chunk header salvages nothing and says so.
            let (none, c) = cut_last_chunk(&bytes, n, 0.0);
            assert_eq!(none, 0, "{name}");
            assert!(
                c.report
                    .damage
                    .last()
                    .unwrap()
                    .reason
                    .contains("header is cut"),
                "{name}"
            );
        }
    }

    /// An in-memory [`RangeSource`] that counts the requests and the bytes they asked for.
    struct Counted {
        bytes: Vec<u8>,
        requests: std::sync::atomic::AtomicU64,
        fetched: std::sync::atomic::AtomicU64,
        /// Fail the request after this many (a connection lost mid-read).
        fail_after: u64,
    }

    impl Counted {
        fn new(bytes: Vec<u8>) -> Self {
            Counted {
                bytes,
                requests: 0.into(),
                fetched: 0.into(),
                fail_after: u64::MAX,
            }
        }
        fn fetched(&self) -> u64 {
            self.fetched.load(std::sync::atomic::Ordering::Relaxed)
        }
    }

    impl RangeSource for Counted {
        fn name(&self) -> String {
            "mem://test.mcap".into()
        }
        fn size_bytes(&self) -> std::io::Result<u64> {
            Ok(self.bytes.len() as u64)
        }
        fn read_range(&self, offset: u64, len: u64) -> std::io::Result<Vec<u8>> {
            use std::sync::atomic::Ordering::Relaxed;
            if self.requests.fetch_add(1, Relaxed) >= self.fail_after {
                return Err(std::io::Error::other("connection reset"));
            }
            self.fetched.fetch_add(len, Relaxed);
            Ok(self.bytes[offset as usize..(offset + len) as usize].to_vec())
        }
    }

    /// What a read found, comparable: messages (topic, log time, payload) and the rest.
    fn everything(
        read: impl FnOnce(&mut dyn FnMut(RawMessage<'_>)) -> Contents,
    ) -> (Vec<(String, u64, Vec<u8>)>, String) {
        let mut msgs = Vec::new();
        let c = read(&mut |m: RawMessage<'_>| {
            msgs.push((m.channel.topic.clone(), m.log_time_ns, m.data.to_vec()))
        });
        (
            msgs,
            format!(
                "{:?} {:?} {:?} {:?}",
                c.channels, c.metadata, c.attachments, c.report
            ),
        )
    }

    #[test]
    fn a_ranged_read_gives_what_a_file_read_gives_and_fetches_the_summary_first() {
        // Few chunks, and many (a summary larger than the first tail request), compressed and not.
        let cases = [
            (400, 40, WriterOptions::default()),
            (12_000, 1, WriterOptions::default()),
            (
                300,
                30,
                WriterOptions {
                    default_compression: crate::write::ChunkCompression::None,
                    ..WriterOptions::default()
                },
            ),
        ];
        for (n, per_chunk, opts) in cases {
            let bytes = recording_with(n, per_chunk, &opts);
            let src = Counted::new(bytes.clone());
            let want = everything(|v| read_bytes(&bytes, v).unwrap());
            let got = everything(|v| read_ranged(&src, true, v).unwrap());
            assert_eq!(got.0.len() as u64, n + 1);
            assert_eq!(got, want, "{n} messages, {per_chunk} a chunk");
            // Everything was fetched once: no byte twice but the head and the tail.
            assert!(
                src.fetched() <= bytes.len() as u64 + RANGED_HEAD + RANGED_TAIL,
                "{} of {}",
                src.fetched(),
                bytes.len()
            );
            // Without messages: the head, the tail (and the rest of a long summary), metadata
            // and attachments; no chunk.
            let summary_only = Counted::new(bytes.clone());
            let c = read_ranged(&summary_only, false, |_| panic!("no message")).unwrap();
            let file = read_bytes_releasing(&bytes, false, false, |_| {}, None).unwrap();
            assert_eq!(
                format!("{:?} {:?}", c.metadata, c.channels),
                format!("{:?} {:?}", file.metadata, file.channels)
            );
            assert!(c.metadata_named(crate::trial::METADATA_NAME).is_some());
            let summary_len = {
                let (start, len) = summary_section(&bytes);
                (bytes.len() - start).min(len + 64)
            };
            let bound = RANGED_HEAD + RANGED_TAIL.max(summary_len as u64 + 64) + 16_384;
            assert!(
                summary_only.fetched() <= bound,
                "{n}: {} bytes fetched, bound {bound}",
                summary_only.fetched()
            );
            if per_chunk == 1 {
                assert!(
                    summary_len as u64 > RANGED_TAIL,
                    "the long summary case must need a second request"
                );
                // Nothing of a chunk was fetched: the records outside the chunks and no more.
                let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
                let chunk_bytes: u64 = summary.chunk_indexes.iter().map(|c| c.chunk_length).sum();
                assert!(
                    summary_only.fetched() <= bytes.len() as u64 - chunk_bytes + RANGED_HEAD,
                    "{} fetched; {} outside the chunks",
                    summary_only.fetched(),
                    bytes.len() as u64 - chunk_bytes
                );
            }
        }
    }

    #[test]
    fn a_ranged_read_of_a_damaged_recording_reads_it_whole_and_a_lost_connection_is_an_error() {
        let bytes = recording(200, 20);
        let cut = bytes[..bytes.len() * 2 / 3].to_vec();
        let src = Counted::new(cut.clone());
        let want = everything(|v| read_bytes(&cut, v).unwrap());
        let got = everything(|v| read_ranged(&src, true, v).unwrap());
        assert_eq!(got, want);
        assert!(got.1.contains("Linear"), "{}", got.1);
        // A request that fails mid-read fails the read, naming the recording: no silent gap.
        let mut src = Counted::new(bytes.clone());
        src.fail_after = 6;
        let err = read_ranged(&src, true, |_| {}).unwrap_err().to_string();
        assert!(
            err.contains("mem://test.mcap") && err.contains("connection reset"),
            "{err}"
        );
        // Not MCAP at all.
        let err = read_ranged(
            &Counted::new(b"PAR1 not an mcap file".to_vec()),
            true,
            |_| {},
        )
        .unwrap_err();
        assert!(matches!(err, IngestError::NotMcap { .. }), "{err}");
    }

    #[test]
    fn complete_file_is_read_through_the_index() {
        let bytes = recording(100, 10);
        let (got, c) = xs(&bytes);
        assert_eq!(got, (0..100).collect::<Vec<_>>());
        assert_eq!(c.report.mode, ReadMode::Indexed);
        assert!(c.report.is_intact(), "{:?}", c.report);
        assert_eq!(c.report.profile, "ros2");
        assert!(c.metadata_named("fieldcal.trial").is_some());
        assert!(c.attachment_named("environment.json").is_some());
        assert_eq!(
            c.channels
                .values()
                .find(|ch| ch.topic == "/odom")
                .unwrap()
                .type_name,
            "nav_msgs/msg/Odometry"
        );
    }

    #[test]
    fn truncated_file_keeps_every_complete_chunk() {
        let bytes = recording(100, 10);
        let (_, full) = xs(&bytes);
        assert!(full.report.chunks_read >= 10);
        // Cut at every 97th byte: the result is always a prefix, verified in whole chunks of 10
        // (a cut chunk may add a few salvaged, unverified ones).
        for cut in (16..bytes.len()).step_by(97) {
            let (got, c) = xs_verified(&bytes[..cut]);
            assert_eq!(c.report.mode, ReadMode::Linear);
            assert!(!c.report.complete);
            let xs: Vec<u64> = got.iter().map(|&(x, _)| x).collect();
            assert_eq!(
                xs,
                (0..got.len() as u64).collect::<Vec<_>>(),
                "cut {cut}: not a prefix"
            );
            let verified = got.iter().filter(|&&(_, v)| v).count();
            assert!(
                verified % 10 == 0 || verified == 100,
                "cut {cut}: {verified} verified messages, not whole chunks"
            );
            assert!(got.len() - verified < 10, "cut {cut}");
        }
        // Cutting just the end magic still recovers everything.
        let (got, _) = xs(&bytes[..bytes.len() - 8]);
        assert_eq!(got.len(), 100);
    }

    #[test]
    fn bit_flips_lose_at_most_the_damaged_chunk() {
        let bytes = recording(100, 10);
        let mut rng = 0x2545F4914F6CDD1Du64;
        for _ in 0..200 {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let mut b = bytes.clone();
            let at = 8 + (rng as usize) % (b.len() - 16);
            b[at] ^= 1 << (rng % 8);
            let Ok((got, c)) = std::panic::catch_unwind(|| xs(&b)) else {
                panic!("panic on flip at {at}")
            };
            // Whatever survives is correct, in order, and at most one chunk (10) is lost,
            // unless the flip hit the metadata/schema area shared by all.
            assert!(
                got.windows(2).all(|w| w[0] < w[1]),
                "flip at {at}: out of order"
            );
            if got.len() < 90 {
                assert!(
                    !c.report.damage.is_empty() || c.report.messages_without_channel > 0,
                    "flip at {at}: lost data silently"
                );
            }
        }
    }

    /// Offset of the footer record and its summary_start, for a file written by TrialWriter.
    fn footer_of(bytes: &[u8]) -> (usize, usize) {
        let f = bytes.len() - MAGIC.len() - (1 + 8 + 20);
        assert_eq!(bytes[f], op::FOOTER);
        (f, le_u64(&bytes[f + 9..]) as usize)
    }

    /// The crafted-file recipe: set the footer's summary CRC to 0 ("not checked") and let
    /// `patch` rewrite the body of the first summary record with opcode `opcode`.
    fn crafted(mut bytes: Vec<u8>, opcode: u8, patch: impl FnOnce(&mut [u8])) -> Vec<u8> {
        let (f, summary_start) = footer_of(&bytes);
        assert!(
            summary_start > 0 && summary_start < f,
            "the writer wrote a summary"
        );
        bytes[f + 25..f + 29].copy_from_slice(&0u32.to_le_bytes());
        let mut p = summary_start;
        while p < f {
            let len = le_u64(&bytes[p + 1..]) as usize;
            if bytes[p] == opcode {
                patch(&mut bytes[p + 9..p + 9 + len]);
                return bytes;
            }
            p += 9 + len;
        }
        panic!("no summary record with opcode 0x{opcode:02x}");
    }

    /// Rewrite the (offset, length) that MetadataIndex and AttachmentIndex bodies start with.
    fn set_offset_length(offset: u64, length: u64) -> impl FnOnce(&mut [u8]) {
        move |body| {
            body[..8].copy_from_slice(&offset.to_le_bytes());
            body[8..16].copy_from_slice(&length.to_le_bytes());
        }
    }

    /// Read a crafted file: no panic, all messages, and the index damage reported.
    fn assert_recovers(bytes: &[u8], n: u64) -> Contents {
        let (got, c) = xs(bytes);
        assert_eq!(got, (0..n).collect::<Vec<_>>(), "{:?}", c.report);
        assert!(
            !c.report.is_intact(),
            "a summary pointing outside the file is damage: {:?}",
            c.report
        );
        assert!(
            c.report
                .damage
                .iter()
                .any(|d| d.reason.contains("outside the file")),
            "{:?}",
            c.report.damage
        );
        // The records the bad index pointed at are still in the file and are found by the scan.
        assert!(
            c.metadata_named("fieldcal.trial").is_some(),
            "{:?}",
            c.metadata
        );
        assert!(
            c.attachment_named("environment.json").is_some(),
            "{:?}",
            c.attachments
        );
        assert_eq!(
            c.channels
                .values()
                .find(|ch| ch.topic == "/odom")
                .unwrap()
                .type_name,
            "nav_msgs/msg/Odometry"
        );
        c
    }

    #[test]
    fn crafted_metadata_index_overflow_does_not_panic() {
        let good = recording(30, 10);
        for (offset, length) in [
            (u64::MAX, 2),
            (u64::MAX - 8, 100),
            (16, u64::MAX),
            (u64::MAX, u64::MAX),
        ] {
            let bytes = crafted(
                good.clone(),
                op::METADATA_INDEX,
                set_offset_length(offset, length),
            );
            assert!(
                summary_crc_ok(&bytes),
                "CRC 0 means the summary is not checked"
            );
            assert_recovers(&bytes, 30);
        }
    }

    #[test]
    fn crafted_attachment_index_overflow_does_not_panic() {
        let good = recording(30, 10);
        for (offset, length) in [
            (u64::MAX, 2),
            (u64::MAX - 8, 100),
            (16, u64::MAX),
            (u64::MAX, u64::MAX),
        ] {
            let bytes = crafted(
                good.clone(),
                op::ATTACHMENT_INDEX,
                set_offset_length(offset, length),
            );
            assert_recovers(&bytes, 30);
        }
    }

    #[test]
    fn crafted_metadata_index_out_of_range_does_not_panic() {
        // No overflow, but past the end of the file (mcap::read::metadata says BadIndex).
        let good = recording(30, 10);
        let len = good.len() as u64;
        for (offset, length) in [(len - 4, 100), (len + 1000, 10), (8, len)] {
            let bytes = crafted(
                good.clone(),
                op::METADATA_INDEX,
                set_offset_length(offset, length),
            );
            assert_recovers(&bytes, 30);
        }
    }

    #[test]
    fn crafted_attachment_index_out_of_range_does_not_panic() {
        let good = recording(30, 10);
        let len = good.len() as u64;
        for (offset, length) in [(len - 4, 100), (len + 1000, 10), (8, len)] {
            let bytes = crafted(
                good.clone(),
                op::ATTACHMENT_INDEX,
                set_offset_length(offset, length),
            );
            assert_recovers(&bytes, 30);
        }
    }

    #[test]
    fn crafted_chunk_index_out_of_range_does_not_panic() {
        // ChunkIndex body: message_start_time u64 | message_end_time u64 | chunk_start_offset u64
        // | chunk_length u64 | ...
        let good = recording(30, 10);
        for (offset, length) in [
            (u64::MAX, 2),
            (u64::MAX - 8, 100),
            (16, u64::MAX),
            (good.len() as u64 + 7, 10),
        ] {
            let bytes = crafted(good.clone(), op::CHUNK_INDEX, |body| {
                body[16..24].copy_from_slice(&offset.to_le_bytes());
                body[24..32].copy_from_slice(&length.to_le_bytes());
            });
            assert_recovers(&bytes, 30);
        }
    }

    #[test]
    fn crafted_index_overflow_in_small_file_without_messages_does_not_panic() {
        // The minimal form of the crafted file: header, one metadata record, a summary with
        // statistics (no messages, so no chunk indexes) and a metadata index claiming
        // offset u64::MAX.
        let mut w = TrialWriter::new(Cursor::new(Vec::new()), &WriterOptions::default()).unwrap();
        w.write_metadata("m", BTreeMap::from([("k".to_string(), "v".to_string())]))
            .unwrap();
        let good = w.finish().unwrap().into_inner();
        let c = read_bytes(&good, |_| {}).unwrap();
        assert_eq!(c.report.mode, ReadMode::Indexed, "{:?}", c.report);
        assert!(c.report.is_intact());
        for (offset, length) in [(u64::MAX, 2), (16, u64::MAX), (good.len() as u64, 1)] {
            let bytes = crafted(
                good.clone(),
                op::METADATA_INDEX,
                set_offset_length(offset, length),
            );
            let c = read_bytes(&bytes, |_| {}).unwrap();
            assert_eq!(c.report.messages_read, 0);
            assert!(
                c.report
                    .damage
                    .iter()
                    .any(|d| d.reason.contains("outside the file")),
                "{:?}",
                c.report.damage
            );
            assert_eq!(
                c.metadata_named("m")
                    .and_then(|m| m.get("k"))
                    .map(String::as_str),
                Some("v")
            );
        }
    }

    #[test]
    fn in_range_but_wrong_index_is_reported_not_fatal() {
        // In bounds but pointing at the wrong record: still indexed, reported as before.
        let good = recording(30, 10);
        let bytes = crafted(
            good,
            op::METADATA_INDEX,
            set_offset_length(MAGIC.len() as u64, 10),
        );
        let (got, c) = xs(&bytes);
        assert_eq!(got, (0..30).collect::<Vec<_>>());
        assert_eq!(c.report.mode, ReadMode::Indexed);
        assert!(
            c.report
                .damage
                .iter()
                .any(|d| d.reason.starts_with("metadata `fieldcal.trial`")),
            "{:?}",
            c.report.damage
        );
    }

    #[test]
    fn not_mcap_is_a_clear_error() {
        assert!(matches!(
            read_bytes(b"hello world, not a recording", |_| {}),
            Err(IngestError::NotMcap { .. })
        ));
        assert!(matches!(
            read_bytes(b"", |_| {}),
            Err(IngestError::NotMcap { .. })
        ));
    }

    /// Issue 10: a chunk header's uncompressed size is untrusted; one far beyond what its
    /// compressed bytes can hold is damage, refused before anything is allocated for it.
    #[test]
    fn a_chunk_claiming_far_more_than_it_can_hold_is_refused_before_allocating() {
        let mut bytes = recording(10, 10);
        let mut pos = MAGIC.len();
        let chunk = loop {
            let len = le_u64(&bytes[pos + 1..]) as usize;
            if bytes[pos] == op::CHUNK {
                break pos;
            }
            pos += 9 + len;
        };
        // Chunk body: start u64, end u64, uncompressed_size u64, ...
        let at = chunk + 9 + 16;
        bytes[at..at + 8].copy_from_slice(&400_000_000u64.to_le_bytes());
        let (got, c) = xs(&bytes);
        assert!(got.is_empty(), "{got:?}");
        assert!(
            c.report
                .damage
                .iter()
                .any(|d| d.reason.contains("claims 400000000 uncompressed bytes")),
            "{:?}",
            c.report.damage
        );
    }
}
