//! Writing trial recordings: MCAP with profile `ros2`, `ros2msg` schemas, `cdr` messages,
//! chunks compressed per topic (zstd, lz4 or none), message indexes and a summary.
//!
//! The records are laid out here rather than by `mcap::Writer`, whose one compression per file
//! would spend the recorder's CPU on JPEG and PNG bytes that no compressor shrinks. Each
//! compression has its own open chunk; a chunk is closed when it reaches the target size and
//! on every [`TrialWriter::flush`], so chunks of different compressions may overlap in time
//! (MCAP allows it: the chunk and message indexes say where each message is). Schema and
//! channel records are written outside chunks when a topic is first used, before any chunk
//! that holds its messages.
//!
//! A closed zstd or lz4 chunk is compressed on a thread of its own while the next chunks
//! fill. Up to [`WriterOptions::compression_threads`] chunks are compressed at once (closing
//! one more first writes the oldest, waiting for it if need be), so a stream faster than one
//! core compresses spreads over the cores. A recording with an uncompressed topic (camera
//! frames) gains less: opening its streamed chunk waits for every chunk in flight (nothing
//! may land inside it), so there at most one is compressed while the frames stream. Finished chunks are written in the order they were
//! closed, and every write of another record first waits for all of them, so the file holds
//! records in the order they were closed and every offset is taken when its record is
//! written. A flush waits for them too: after it returns, the chunks closed so far are with
//! the OS.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crate::msgs::RosMessage;
use crate::schema;
use crate::trial::{Environment, TrialMetadata, ENVIRONMENT_ATTACHMENT, METADATA_NAME};
use crate::{IngestError, Result};

/// How the records of a chunk are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ChunkCompression {
    /// Stored as they are: for payloads that are already compressed (JPEG, PNG).
    None,
    /// lz4 frame format: fast, modest ratio.
    Lz4,
    /// zstd (level 3): scans, odometry, IMU and other structured messages.
    Zstd,
}

impl ChunkCompression {
    const ALL: [ChunkCompression; 3] = [
        ChunkCompression::None,
        ChunkCompression::Lz4,
        ChunkCompression::Zstd,
    ];

    /// The chunk record's `compression` field.
    pub fn mcap_name(self) -> &'static str {
        match self {
            ChunkCompression::None => "",
            ChunkCompression::Lz4 => "lz4",
            ChunkCompression::Zstd => "zstd",
        }
    }

    /// The name on the command line (`none`, `lz4`, `zstd`).
    pub fn name(self) -> &'static str {
        match self {
            ChunkCompression::None => "none",
            ChunkCompression::Lz4 => "lz4",
            ChunkCompression::Zstd => "zstd",
        }
    }

    fn slot(self) -> usize {
        self as usize
    }
}

impl FromStr for ChunkCompression {
    type Err = IngestError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "none" => Ok(ChunkCompression::None),
            "lz4" => Ok(ChunkCompression::Lz4),
            "zstd" => Ok(ChunkCompression::Zstd),
            other => Err(IngestError::UnknownCompression(other.to_string())),
        }
    }
}

/// Message types whose payload is already compressed: chunks of their topics are stored
/// uncompressed by default.
pub const PRECOMPRESSED_TYPES: &[&str] = &["sensor_msgs/msg/CompressedImage"];

/// Chunking and compression of a recording.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Target uncompressed chunk size; chunks are also closed on every [`TrialWriter::flush`].
    pub chunk_size_bytes: u64,
    /// Compression of a topic's chunks, by topic name; wins over the two defaults below.
    pub topic_compression: BTreeMap<String, ChunkCompression>,
    /// Topics of a [`PRECOMPRESSED_TYPES`] type not named in `topic_compression` (default none).
    pub precompressed_compression: ChunkCompression,
    /// Every other topic (default zstd).
    pub default_compression: ChunkCompression,
    /// Closed chunks compressed at once, each on a thread of its own (at least 1). Default: the
    /// cores available, at most 4. Only a stream faster than one core compresses has more than
    /// one chunk in flight; each holds a chunk's records and its compressed bytes.
    pub compression_threads: usize,
}

/// The default of [`WriterOptions::compression_threads`]: the cores available, 1 to 4.
pub fn default_compression_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, 4)
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            chunk_size_bytes: 4 * 1024 * 1024,
            topic_compression: BTreeMap::new(),
            precompressed_compression: ChunkCompression::None,
            default_compression: ChunkCompression::Zstd,
            compression_threads: default_compression_threads(),
        }
    }
}

impl WriterOptions {
    /// The compression of the chunks that hold `topic`'s messages of type `type_name`.
    pub fn compression_for(&self, topic: &str, type_name: &str) -> ChunkCompression {
        if let Some(c) = self.topic_compression.get(topic) {
            *c
        } else if PRECOMPRESSED_TYPES.contains(&type_name) {
            self.precompressed_compression
        } else {
            self.default_compression
        }
    }

    /// Every chunk compressed the same way (`--compression` of old: one compression per file).
    pub fn uniform(compression: ChunkCompression) -> Self {
        WriterOptions {
            precompressed_compression: compression,
            default_compression: compression,
            ..WriterOptions::default()
        }
    }

    /// Apply one `TOPIC=none|lz4|zstd` setting; `*=METHOD` sets both defaults.
    pub fn set_compression(&mut self, setting: &str) -> Result<()> {
        let (topic, method) = setting
            .rsplit_once('=')
            .ok_or_else(|| IngestError::UnknownCompression(setting.to_string()))?;
        let c: ChunkCompression = method.parse()?;
        if topic == "*" {
            self.precompressed_compression = c;
            self.default_compression = c;
        } else if topic.is_empty() {
            return Err(IngestError::UnknownCompression(setting.to_string()));
        } else {
            self.topic_compression.insert(topic.to_string(), c);
        }
        Ok(())
    }
}

/// A `Write + Seek` that counts the bytes that reached it, in a counter others can read.
pub struct Counting<W> {
    inner: W,
    bytes: Arc<AtomicU64>,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.bytes.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counting<W> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// MCAP opcodes and the little-endian field encodings of the specification.
mod rec {
    pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const ATTACHMENT: u8 = 0x09;
    pub const ATTACHMENT_INDEX: u8 = 0x0A;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;

    pub fn u16(b: &mut Vec<u8>, v: u16) {
        b.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(b: &mut Vec<u8>, v: u32) {
        b.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(b: &mut Vec<u8>, v: u64) {
        b.extend_from_slice(&v.to_le_bytes());
    }
    pub fn string(b: &mut Vec<u8>, s: &str) {
        u32(b, s.len() as u32);
        b.extend_from_slice(s.as_bytes());
    }
    /// `map<string, string>`: byte length, then the entries in key order.
    pub fn string_map(b: &mut Vec<u8>, m: &std::collections::BTreeMap<String, String>) {
        let len: usize = m.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
        u32(b, len as u32);
        for (k, v) in m {
            string(b, k);
            string(b, v);
        }
    }
    /// A whole record: opcode, body length, body.
    pub fn record(op: u8, body: &[u8]) -> Vec<u8> {
        let mut b = Vec::with_capacity(9 + body.len());
        b.push(op);
        u64(&mut b, body.len() as u64);
        b.extend_from_slice(body);
        b
    }
}

/// The records of one chunk being filled, uncompressed.
#[derive(Default)]
struct OpenChunk {
    records: Vec<u8>,
    /// Smallest and largest message log time.
    bounds_ns: Option<(u64, u64)>,
    /// Per channel: (log time, offset of the message record in `records`).
    index: BTreeMap<u16, Vec<(u64, u64)>>,
}

/// The uncompressed chunk being written straight to the file, one copy from the message to
/// the OS: a placeholder header first (length `u64::MAX`, as a chunk cut by a crash reads),
/// patched when the chunk closes.
struct StreamedChunk {
    /// File offset of the chunk's opcode.
    offset: u64,
    records_len: u64,
    /// CRC of the records so far.
    crc: crc32fast::Hasher,
    bounds_ns: Option<(u64, u64)>,
    index: BTreeMap<u16, Vec<(u64, u64)>>,
}

/// Chunk record up to its records: opcode, length, start, end, uncompressed size, CRC, empty
/// compression name, records length.
const STREAMED_HEAD_LEN: u64 = 9 + 8 + 8 + 8 + 4 + 4 + 8;

fn uncompressed_chunk_head(
    bounds_ns: (u64, u64),
    records_len: u64,
    crc: u32,
    record_len: u64,
) -> Vec<u8> {
    let mut head = Vec::with_capacity(STREAMED_HEAD_LEN as usize);
    head.push(rec::CHUNK);
    rec::u64(&mut head, record_len);
    rec::u64(&mut head, bounds_ns.0);
    rec::u64(&mut head, bounds_ns.1);
    rec::u64(&mut head, records_len);
    rec::u32(&mut head, crc);
    rec::string(&mut head, "");
    rec::u64(&mut head, records_len);
    head
}

/// A closed chunk on its compression thread.
struct PendingChunk {
    compression: ChunkCompression,
    worker: std::thread::JoinHandle<Result<CompressedChunk>>,
}

/// What the compression thread hands back: the chunk (its records buffer for reuse), the CRC
/// of its records, the compressed bytes (empty for [`ChunkCompression::None`]) and the zstd
/// context for the next chunk.
struct CompressedChunk {
    chunk: OpenChunk,
    uncompressed_crc: u32,
    data: Vec<u8>,
    zstd: Option<zstd::bulk::Compressor<'static>>,
}

/// CRC and compression of one closed chunk (on the compression thread), into `out`.
fn compress_chunk(
    chunk: OpenChunk,
    compression: ChunkCompression,
    mut out: Vec<u8>,
    mut zstd: Option<zstd::bulk::Compressor<'static>>,
) -> Result<CompressedChunk> {
    let uncompressed_crc = crc32fast::hash(&chunk.records);
    out.clear();
    match compression {
        ChunkCompression::None => {}
        ChunkCompression::Zstd => {
            if zstd.is_none() {
                zstd = Some(zstd::bulk::Compressor::new(0)?);
            }
            let z = zstd.as_mut().expect("set just above");
            out.reserve(zstd::compress_bound(chunk.records.len()));
            z.compress_to_buffer(&chunk.records, &mut out)?;
        }
        ChunkCompression::Lz4 => {
            let mut enc = lz4::EncoderBuilder::new()
                // The chunk has its own CRC; no block checksums (as the mcap crate writes).
                .block_checksum(lz4::liblz4::BlockChecksum::NoBlockChecksum)
                .build(out)?;
            enc.write_all(&chunk.records)?;
            let (buf, done) = enc.finish();
            done?;
            out = buf;
        }
    }
    Ok(CompressedChunk {
        chunk,
        uncompressed_crc,
        data: out,
        zstd,
    })
}

struct ChunkIndexEntry {
    bounds_ns: (u64, u64),
    offset: u64,
    length: u64,
    message_index_offsets: BTreeMap<u16, u64>,
    message_index_length: u64,
    compression: ChunkCompression,
    compressed_size: u64,
    uncompressed_size: u64,
}

struct AttachmentIndexEntry {
    offset: u64,
    length: u64,
    log_time_ns: u64,
    create_time_ns: u64,
    data_size: u64,
    name: String,
    media_type: String,
}

/// Writes one trial recording. Channels are registered on first use of a topic.
pub struct TrialWriter<W: Write + Seek> {
    out: Counting<W>,
    /// File offset of the next byte.
    position: u64,
    /// CRC of the data section so far (from the magic on).
    data_crc: crc32fast::Hasher,
    options: WriterOptions,
    channels: HashMap<String, (u16, String)>,
    /// Per channel id: schema id, topic, compression.
    channel_records: BTreeMap<u16, (u16, String, ChunkCompression)>,
    /// Per schema id: name, definition; and type name → schema id.
    schema_records: BTreeMap<u16, (String, String)>,
    schema_ids: HashMap<String, u16>,
    sequences: HashMap<u16, u32>,
    channel_message_counts: BTreeMap<u16, u64>,
    bounds_ns: Option<(u64, u64)>,
    /// One open chunk per compression ([`ChunkCompression::slot`]); uncompressed chunks are
    /// streamed instead (`streamed`), so the `None` slot stays empty.
    open: [OpenChunk; 3],
    streamed: Option<StreamedChunk>,
    chunk_indexes: Vec<ChunkIndexEntry>,
    attachment_indexes: Vec<AttachmentIndexEntry>,
    metadata_indexes: Vec<(u64, u64, String)>,
    /// Chunks closed and being compressed on their threads, the oldest first (written by
    /// `drain` and `drain_oldest`).
    pending: std::collections::VecDeque<PendingChunk>,
    /// Per compression, records buffers of chunks already written, for the next ones.
    spare_records: [Vec<Vec<u8>>; 3],
    /// zstd contexts and output buffers of chunks already written, for the next ones.
    zstd: Vec<zstd::bulk::Compressor<'static>>,
    compressed: Vec<Vec<u8>>,
    messages: u64,
    bytes: Arc<AtomicU64>,
}

impl TrialWriter<BufWriter<File>> {
    /// Create (truncate) `path` and write the MCAP header.
    pub fn create(path: &Path, options: &WriterOptions) -> Result<Self> {
        let file = File::create(path).map_err(|e| IngestError::io(path, e))?;
        // Payloads of 128 KiB and more (camera frames, compressed chunks) pass the buffer and
        // go to the OS straight from the message: one copy.
        TrialWriter::new(BufWriter::with_capacity(128 << 10, file), options)
    }
}

impl<W: Write + Seek> TrialWriter<W> {
    pub fn new(w: W, options: &WriterOptions) -> Result<Self> {
        let bytes = Arc::new(AtomicU64::new(0));
        let mut tw = TrialWriter {
            out: Counting {
                inner: w,
                bytes: bytes.clone(),
            },
            position: 0,
            data_crc: crc32fast::Hasher::new(),
            options: options.clone(),
            channels: HashMap::new(),
            channel_records: BTreeMap::new(),
            schema_records: BTreeMap::new(),
            schema_ids: HashMap::new(),
            sequences: HashMap::new(),
            channel_message_counts: BTreeMap::new(),
            bounds_ns: None,
            open: Default::default(),
            streamed: None,
            chunk_indexes: Vec::new(),
            attachment_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            pending: Default::default(),
            spare_records: Default::default(),
            zstd: Vec::new(),
            compressed: Vec::new(),
            messages: 0,
            bytes,
        };
        tw.put(rec::MAGIC)?;
        let mut body = Vec::new();
        rec::string(&mut body, "ros2");
        rec::string(&mut body, concat!("fieldcal ", env!("CARGO_PKG_VERSION")));
        tw.put(&rec::record(rec::HEADER, &body))?;
        Ok(tw)
    }

    /// Close a streamed chunk and write a compressed one still on its thread: after this,
    /// `position` is where the next record lands.
    fn settle(&mut self) -> Result<()> {
        self.close_streamed()?;
        self.drain()
    }

    /// Append bytes of the data section (after closing a streamed chunk: nothing else may
    /// land inside it).
    fn put(&mut self, bytes: &[u8]) -> Result<()> {
        self.settle()?;
        self.put_settled(bytes)
    }

    /// [`TrialWriter::put`] without settling first: for the message indexes that follow the
    /// chunk just written (settling there would write the next chunk in flight between them).
    fn put_settled(&mut self, bytes: &[u8]) -> Result<()> {
        self.out.write_all(bytes)?;
        self.data_crc.update(bytes);
        self.position += bytes.len() as u64;
        Ok(())
    }

    /// Write the `fieldcal.trial` Metadata record.
    pub fn write_trial_metadata(&mut self, md: &TrialMetadata) -> Result<()> {
        self.write_metadata(METADATA_NAME, md.to_map())
    }

    /// Write any Metadata record.
    pub fn write_metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<()> {
        let mut body = Vec::new();
        rec::string(&mut body, name);
        rec::string_map(&mut body, &map);
        let record = rec::record(rec::METADATA, &body);
        // Its offset is known once a streamed chunk before it is closed and a compressed one
        // written.
        self.settle()?;
        self.metadata_indexes
            .push((self.position, record.len() as u64, name.to_string()));
        self.put(&record)
    }

    /// Attach `environment.json`.
    pub fn write_environment(&mut self, env: &Environment, log_time_ns: u64) -> Result<()> {
        self.attach(
            ENVIRONMENT_ATTACHMENT,
            "application/json",
            &env.to_json(),
            log_time_ns,
        )
    }

    /// Write any Attachment record.
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        data: &[u8],
        log_time_ns: u64,
    ) -> Result<()> {
        // create_time = log_time keeps simulated recordings byte-for-byte reproducible.
        let mut body = Vec::with_capacity(data.len() + 64);
        rec::u64(&mut body, log_time_ns);
        rec::u64(&mut body, log_time_ns);
        rec::string(&mut body, name);
        rec::string(&mut body, media_type);
        rec::u64(&mut body, data.len() as u64);
        body.extend_from_slice(data);
        let crc = crc32fast::hash(&body);
        rec::u32(&mut body, crc);
        let record = rec::record(rec::ATTACHMENT, &body);
        self.settle()?;
        self.attachment_indexes.push(AttachmentIndexEntry {
            offset: self.position,
            length: record.len() as u64,
            log_time_ns,
            create_time_ns: log_time_ns,
            data_size: data.len() as u64,
            name: name.to_string(),
            media_type: media_type.to_string(),
        });
        self.put(&record)
    }

    /// Channel id for `topic`, registering schema and channel on first use. A topic keeps the
    /// type it was first written with; another type on the same topic is an error.
    pub fn channel(&mut self, topic: &str, type_name: &str) -> Result<u16> {
        if let Some((id, existing)) = self.channels.get(topic) {
            if existing != type_name {
                return Err(IngestError::Recorder(format!(
                    "topic {topic}: type `{type_name}` conflicts with `{existing}` already recorded on it"
                )));
            }
            return Ok(*id);
        }
        let schema_id = match self.schema_ids.get(type_name) {
            Some(id) => *id,
            None => {
                let text =
                    schema::full_definition(type_name).ok_or_else(|| IngestError::UnknownType {
                        topic: topic.to_string(),
                        type_name: type_name.to_string(),
                    })?;
                let id = next_id(self.schema_records.len(), "schemas", topic)?;
                self.put(&schema_record(id, type_name, &text))?;
                self.schema_records
                    .insert(id, (type_name.to_string(), text.to_string()));
                self.schema_ids.insert(type_name.to_string(), id);
                id
            }
        };
        let id = next_id(self.channel_records.len(), "channels", topic)?;
        self.put(&channel_record(id, schema_id, topic))?;
        let compression = self.options.compression_for(topic, type_name);
        self.channel_records
            .insert(id, (schema_id, topic.to_string(), compression));
        self.channels
            .insert(topic.to_string(), (id, type_name.to_string()));
        Ok(id)
    }

    /// Write already-serialised CDR bytes into the open chunk of the channel's compression.
    pub fn write_raw(
        &mut self,
        channel_id: u16,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let Some((_, _, compression)) = self.channel_records.get(&channel_id) else {
            return Err(IngestError::Recorder(format!(
                "channel {channel_id} was never registered"
            )));
        };
        let slot = compression.slot();
        let seq = self.sequences.entry(channel_id).or_insert(0);
        *seq = seq.wrapping_add(1);
        let seq = *seq;
        self.bounds_ns = Some(widen(self.bounds_ns, log_time_ns));
        *self.channel_message_counts.entry(channel_id).or_insert(0) += 1;
        self.messages += 1;
        if *compression == ChunkCompression::None {
            return self.stream_message(channel_id, seq, log_time_ns, publish_time_ns, data);
        }
        let chunk = &mut self.open[slot];
        let offset = chunk.records.len() as u64;
        let records = &mut chunk.records;
        records.reserve(9 + 22 + data.len());
        records.push(rec::MESSAGE);
        rec::u64(records, 22 + data.len() as u64);
        rec::u16(records, channel_id);
        rec::u32(records, seq);
        rec::u64(records, log_time_ns);
        rec::u64(records, publish_time_ns);
        records.extend_from_slice(data);
        chunk
            .index
            .entry(channel_id)
            .or_default()
            .push((log_time_ns, offset));
        chunk.bounds_ns = Some(widen(chunk.bounds_ns, log_time_ns));
        if self.open[slot].records.len() as u64 >= self.options.chunk_size_bytes {
            self.close_chunk(slot)?;
        }
        Ok(())
    }

    /// Encode and write a typed message; `log_time_ns` is receive time, `publish_time_ns` is
    /// set to the same value.
    pub fn write<M: RosMessage>(&mut self, topic: &str, log_time_ns: u64, msg: &M) -> Result<()> {
        let id = self.channel(topic, M::TYPE_NAME)?;
        self.write_raw(id, log_time_ns, log_time_ns, &msg.to_cdr())
    }

    /// One message record into the streamed uncompressed chunk, opened here when none is.
    fn stream_message(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        if self.streamed.is_none() {
            self.drain()?;
            let head = uncompressed_chunk_head((0, 0), u64::MAX, 0, u64::MAX);
            // Not in the data section CRC yet: the patched header is, at close.
            self.out.write_all(&head)?;
            self.streamed = Some(StreamedChunk {
                offset: self.position,
                records_len: 0,
                crc: crc32fast::Hasher::new(),
                bounds_ns: None,
                index: BTreeMap::new(),
            });
            self.position += head.len() as u64;
        }
        let chunk = self.streamed.as_mut().expect("opened above");
        let mut head = Vec::with_capacity(31);
        head.push(rec::MESSAGE);
        rec::u64(&mut head, 22 + data.len() as u64);
        rec::u16(&mut head, channel_id);
        rec::u32(&mut head, sequence);
        rec::u64(&mut head, log_time_ns);
        rec::u64(&mut head, publish_time_ns);
        self.out.write_all(&head)?;
        self.out.write_all(data)?;
        chunk.crc.update(&head);
        chunk.crc.update(data);
        chunk
            .index
            .entry(channel_id)
            .or_default()
            .push((log_time_ns, chunk.records_len));
        chunk.bounds_ns = Some(widen(chunk.bounds_ns, log_time_ns));
        let written = (head.len() + data.len()) as u64;
        chunk.records_len += written;
        self.position += written;
        if chunk.records_len >= self.options.chunk_size_bytes {
            self.close_streamed()?;
        }
        Ok(())
    }

    /// Patch the streamed chunk's header, then write its message indexes.
    fn close_streamed(&mut self) -> Result<()> {
        let Some(chunk) = self.streamed.take() else {
            return Ok(());
        };
        let crc = chunk.crc.clone().finalize();
        let bounds_ns = chunk.bounds_ns.unwrap_or((0, 0));
        let length = STREAMED_HEAD_LEN + chunk.records_len;
        let head = uncompressed_chunk_head(bounds_ns, chunk.records_len, crc, length - 9);
        // The patch overwrites bytes already counted: past the counter, to the inner writer.
        self.out.inner.seek(SeekFrom::Start(chunk.offset))?;
        self.out.inner.write_all(&head)?;
        self.out.inner.seek(SeekFrom::End(0))?;
        self.data_crc.update(&head);
        self.data_crc
            .combine(&crc32fast::Hasher::new_with_initial_len(
                crc,
                chunk.records_len,
            ));
        self.write_message_indexes(
            ChunkIndexEntry {
                bounds_ns,
                offset: chunk.offset,
                length,
                message_index_offsets: BTreeMap::new(),
                message_index_length: 0,
                compression: ChunkCompression::None,
                compressed_size: chunk.records_len,
                uncompressed_size: chunk.records_len,
            },
            &chunk.index,
        )
    }

    /// The message indexes of a chunk just written, and its chunk index entry.
    fn write_message_indexes(
        &mut self,
        mut entry: ChunkIndexEntry,
        index: &BTreeMap<u16, Vec<(u64, u64)>>,
    ) -> Result<()> {
        let index_start = self.position;
        for (channel_id, entries) in index {
            let mut body = Vec::with_capacity(6 + 16 * entries.len());
            rec::u16(&mut body, *channel_id);
            rec::u32(&mut body, (16 * entries.len()) as u32);
            for (log_time_ns, at) in entries {
                rec::u64(&mut body, *log_time_ns);
                rec::u64(&mut body, *at);
            }
            entry
                .message_index_offsets
                .insert(*channel_id, self.position);
            self.put_settled(&rec::record(rec::MESSAGE_INDEX, &body))?;
        }
        entry.message_index_length = self.position - index_start;
        self.chunk_indexes.push(entry);
        Ok(())
    }

    /// Close the open chunk of `slot` (if it holds anything): it is compressed on a worker
    /// thread while the next chunks fill, and written (with its message indexes) by
    /// [`TrialWriter::drain`] or [`TrialWriter::drain_oldest`] before anything else reaches
    /// the file. With [`WriterOptions::compression_threads`] chunks in flight already, the
    /// oldest is written first.
    fn close_chunk(&mut self, slot: usize) -> Result<()> {
        if self.open[slot].records.is_empty() {
            return Ok(());
        }
        self.close_streamed()?;
        // Chunks already compressed are written now, in order; then room for this one.
        while self.pending.front().is_some_and(|p| p.worker.is_finished()) {
            self.drain_oldest()?;
        }
        while self.pending.len() >= self.options.compression_threads.max(1) {
            self.drain_oldest()?;
        }
        // The next chunk of this compression fills the buffer of one already written.
        let spare = OpenChunk {
            records: self.spare_records[slot].pop().unwrap_or_default(),
            ..OpenChunk::default()
        };
        let chunk = std::mem::replace(&mut self.open[slot], spare);
        let compression = ChunkCompression::ALL[slot];
        let out = self.compressed.pop().unwrap_or_default();
        let zstd = self.zstd.pop();
        let worker = std::thread::Builder::new()
            .name("fieldcal-compress".into())
            .spawn(move || compress_chunk(chunk, compression, out, zstd))?;
        self.pending.push_back(PendingChunk {
            compression,
            worker,
        });
        Ok(())
    }

    /// Wait for every chunk being compressed and write them, the oldest first. Every write of
    /// another record calls this first, so records reach the file in the order their chunks
    /// were closed.
    fn drain(&mut self) -> Result<()> {
        while !self.pending.is_empty() {
            self.drain_oldest()?;
        }
        Ok(())
    }

    /// Wait for the oldest chunk being compressed (if any) and write it, then its message
    /// indexes.
    fn drain_oldest(&mut self) -> Result<()> {
        let Some(pending) = self.pending.pop_front() else {
            return Ok(());
        };
        let compression = pending.compression;
        let done = pending
            .worker
            .join()
            .map_err(|_| IngestError::Recorder("the chunk compression thread panicked".into()))??;
        if let Some(z) = done.zstd {
            self.zstd.push(z);
        }
        let chunk = done.chunk;
        let data: &[u8] = if compression == ChunkCompression::None {
            &chunk.records
        } else {
            &done.data
        };
        let bounds_ns = chunk.bounds_ns.unwrap_or((0, 0));
        let name = compression.mcap_name();
        let mut head = Vec::with_capacity(9 + 48 + name.len());
        let body_len = 8 + 8 + 8 + 4 + 4 + name.len() as u64 + 8 + data.len() as u64;
        head.push(rec::CHUNK);
        rec::u64(&mut head, body_len);
        rec::u64(&mut head, bounds_ns.0);
        rec::u64(&mut head, bounds_ns.1);
        rec::u64(&mut head, chunk.records.len() as u64);
        rec::u32(&mut head, done.uncompressed_crc);
        rec::string(&mut head, name);
        rec::u64(&mut head, data.len() as u64);
        let offset = self.position;
        let compressed_size = data.len() as u64;
        // The data section CRC over the (possibly large) data without a second pass when the
        // data is the records themselves.
        self.out.write_all(&head)?;
        self.data_crc.update(&head);
        self.out.write_all(data)?;
        if compression == ChunkCompression::None {
            self.data_crc
                .combine(&crc32fast::Hasher::new_with_initial_len(
                    done.uncompressed_crc,
                    compressed_size,
                ));
        } else {
            self.data_crc.update(data);
        }
        self.position += head.len() as u64 + compressed_size;
        let length = head.len() as u64 + compressed_size;
        self.compressed.push(done.data);
        self.write_message_indexes(
            ChunkIndexEntry {
                bounds_ns,
                offset,
                length,
                message_index_offsets: BTreeMap::new(),
                message_index_length: 0,
                compression,
                compressed_size,
                uncompressed_size: chunk.records.len() as u64,
            },
            &chunk.index,
        )?;
        // Keep the buffer's allocation for the chunk after the one filling now.
        let mut records = chunk.records;
        records.clear();
        self.spare_records[compression.slot()].push(records);
        Ok(())
    }

    /// Close every open chunk (a streamed uncompressed one first, as writing any other record
    /// closes it; then the compressed ones, the oldest first) and hand everything to the OS:
    /// after this returns, a SIGKILL of the process loses nothing written so far.
    pub fn flush(&mut self) -> Result<()> {
        let mut slots: Vec<usize> = (0..self.open.len())
            .filter(|s| !self.open[*s].records.is_empty())
            .collect();
        slots.sort_by_key(|s| self.open[*s].bounds_ns);
        for slot in slots {
            self.close_chunk(slot)?;
        }
        self.close_streamed()?;
        self.drain()?;
        self.out.flush()?;
        Ok(())
    }

    /// Bytes handed to the underlying writer so far (a compressed chunk counts once it is
    /// compressed and written, an uncompressed one message by message).
    pub fn bytes_written(&self) -> u64 {
        self.bytes.load(Ordering::Relaxed)
    }

    /// A counter of bytes written that another thread (a status line) can read.
    pub fn bytes_counter(&self) -> Arc<AtomicU64> {
        self.bytes.clone()
    }

    pub fn messages_written(&self) -> u64 {
        self.messages
    }

    /// Write summary, footer and end magic, and return the sink.
    pub fn finish(mut self) -> Result<W> {
        self.flush()?;
        let crc = self.data_crc.clone().finalize();
        let mut body = Vec::new();
        rec::u32(&mut body, crc);
        self.put(&rec::record(rec::DATA_END, &body))?;
        let summary_start = self.position;
        let mut summary = Vec::new();
        let mut offsets = Vec::new();
        let mut group = |summary: &mut Vec<u8>, op: u8, records: Vec<Vec<u8>>| {
            if records.is_empty() {
                return;
            }
            let start = summary_start + summary.len() as u64;
            for r in records {
                summary.extend_from_slice(&r);
            }
            offsets.push((op, start, summary_start + summary.len() as u64 - start));
        };
        let schemas = self
            .schema_records
            .iter()
            .map(|(id, (name, text))| schema_record(*id, name, text))
            .collect();
        group(&mut summary, rec::SCHEMA, schemas);
        let channels = self
            .channel_records
            .iter()
            .map(|(id, (schema_id, topic, _))| channel_record(*id, *schema_id, topic))
            .collect();
        group(&mut summary, rec::CHANNEL, channels);
        let mut stats = Vec::new();
        let bounds_ns = self.bounds_ns.unwrap_or((0, 0));
        rec::u64(&mut stats, self.messages);
        rec::u16(&mut stats, self.schema_records.len() as u16);
        rec::u32(&mut stats, self.channel_records.len() as u32);
        rec::u32(&mut stats, self.attachment_indexes.len() as u32);
        rec::u32(&mut stats, self.metadata_indexes.len() as u32);
        rec::u32(&mut stats, self.chunk_indexes.len() as u32);
        rec::u64(&mut stats, bounds_ns.0);
        rec::u64(&mut stats, bounds_ns.1);
        rec::u32(&mut stats, (10 * self.channel_message_counts.len()) as u32);
        for (id, n) in &self.channel_message_counts {
            rec::u16(&mut stats, *id);
            rec::u64(&mut stats, *n);
        }
        group(
            &mut summary,
            rec::STATISTICS,
            vec![rec::record(rec::STATISTICS, &stats)],
        );
        let chunks = self
            .chunk_indexes
            .iter()
            .map(|c| {
                let mut b = Vec::new();
                rec::u64(&mut b, c.bounds_ns.0);
                rec::u64(&mut b, c.bounds_ns.1);
                rec::u64(&mut b, c.offset);
                rec::u64(&mut b, c.length);
                rec::u32(&mut b, (10 * c.message_index_offsets.len()) as u32);
                for (id, at) in &c.message_index_offsets {
                    rec::u16(&mut b, *id);
                    rec::u64(&mut b, *at);
                }
                rec::u64(&mut b, c.message_index_length);
                rec::string(&mut b, c.compression.mcap_name());
                rec::u64(&mut b, c.compressed_size);
                rec::u64(&mut b, c.uncompressed_size);
                rec::record(rec::CHUNK_INDEX, &b)
            })
            .collect();
        group(&mut summary, rec::CHUNK_INDEX, chunks);
        let attachments = self
            .attachment_indexes
            .iter()
            .map(|a| {
                let mut b = Vec::new();
                rec::u64(&mut b, a.offset);
                rec::u64(&mut b, a.length);
                rec::u64(&mut b, a.log_time_ns);
                rec::u64(&mut b, a.create_time_ns);
                rec::u64(&mut b, a.data_size);
                rec::string(&mut b, &a.name);
                rec::string(&mut b, &a.media_type);
                rec::record(rec::ATTACHMENT_INDEX, &b)
            })
            .collect();
        group(&mut summary, rec::ATTACHMENT_INDEX, attachments);
        let metadata = self
            .metadata_indexes
            .iter()
            .map(|(offset, length, name)| {
                let mut b = Vec::new();
                rec::u64(&mut b, *offset);
                rec::u64(&mut b, *length);
                rec::string(&mut b, name);
                rec::record(rec::METADATA_INDEX, &b)
            })
            .collect();
        group(&mut summary, rec::METADATA_INDEX, metadata);
        let summary_offset_start = summary_start + summary.len() as u64;
        for (op, start, length) in offsets {
            let mut b = Vec::new();
            b.push(op);
            rec::u64(&mut b, start);
            rec::u64(&mut b, length);
            summary.extend_from_slice(&rec::record(rec::SUMMARY_OFFSET, &b));
        }
        // Footer: the summary CRC covers the summary section and the footer up to the CRC.
        summary.push(rec::FOOTER);
        rec::u64(&mut summary, 8 + 8 + 4);
        rec::u64(&mut summary, summary_start);
        rec::u64(&mut summary, summary_offset_start);
        let crc = crc32fast::hash(&summary);
        rec::u32(&mut summary, crc);
        summary.extend_from_slice(rec::MAGIC);
        self.put(&summary)?;
        self.out.flush()?;
        Ok(self.out.inner)
    }
}

/// The id after `count` schemas or channels (ids start at 1; MCAP's are u16): a recording
/// with all 65535 in use refuses `topic`'s messages instead of wrapping to an id in use.
fn next_id(count: usize, what: &str, topic: &str) -> Result<u16> {
    u16::try_from(count + 1).map_err(|_| {
        IngestError::Recorder(format!(
            "topic {topic}: this recording already holds {count} {what}, the most MCAP ids allow"
        ))
    })
}

fn widen(bounds: Option<(u64, u64)>, t: u64) -> (u64, u64) {
    match bounds {
        None => (t, t),
        Some((a, b)) => (a.min(t), b.max(t)),
    }
}

fn schema_record(id: u16, name: &str, text: &str) -> Vec<u8> {
    let mut body = Vec::with_capacity(text.len() + name.len() + 32);
    rec::u16(&mut body, id);
    rec::string(&mut body, name);
    rec::string(&mut body, "ros2msg");
    rec::string(&mut body, text);
    rec::record(rec::SCHEMA, &body)
}

fn channel_record(id: u16, schema_id: u16, topic: &str) -> Vec<u8> {
    let mut body = Vec::new();
    rec::u16(&mut body, id);
    rec::u16(&mut body, schema_id);
    rec::string(&mut body, topic);
    rec::string(&mut body, "cdr");
    rec::u32(&mut body, 0); // no channel metadata
    rec::record(rec::CHANNEL, &body)
}

/// Counts of a finished write.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WriteSummary {
    pub messages: u64,
    pub bytes: u64,
}

/// Write recorder items to a finished recording with log time = stamp (simulations and
/// replays). Items keep their order; unknown types are an error naming the topic.
pub fn write_items(
    path: &Path,
    items: impl IntoIterator<Item = crate::record::Item>,
    options: &WriterOptions,
) -> Result<WriteSummary> {
    use crate::record::Item;
    let mut w = TrialWriter::create(path, options)?;
    let mut last_stamp = 0;
    for item in items {
        match item {
            Item::Metadata { name, map } => w.write_metadata(&name, map)?,
            Item::Attachment {
                name,
                media_type,
                data,
            } => w.attach(&name, &media_type, &data, last_stamp)?,
            Item::Message(e) => {
                let id = w.channel(&e.topic, &e.type_name)?;
                w.write_raw(id, e.stamp_ns, e.stamp_ns, &e.data)?;
                last_stamp = e.stamp_ns;
            }
        }
    }
    let messages = w.messages_written();
    let bytes_counter = w.bytes_counter();
    w.finish()?;
    Ok(WriteSummary {
        messages,
        bytes: bytes_counter.load(Ordering::Relaxed),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{CompressedImage, Header, LaserScan, Odometry};
    use crate::read::{read_bytes, ReadMode};
    use std::collections::BTreeSet;
    use std::io::Cursor;

    const IMAGE: &str = "/camera/image/compressed";

    /// (topic, log time, publish time, bytes) of every message, in a canonical order.
    type Messages = Vec<(String, u64, u64, Vec<u8>)>;

    /// A rig interleaving 60 KB pseudo-random "JPEG" frames with scans and odometry over
    /// several chunks (64 KiB target) and flushes; returns the file and what was written.
    fn rig(options: &WriterOptions) -> (Vec<u8>, Messages) {
        let options = WriterOptions {
            chunk_size_bytes: 64 * 1024,
            ..options.clone()
        };
        let mut w = TrialWriter::new(Cursor::new(Vec::new()), &options).unwrap();
        w.write_metadata("m", BTreeMap::from([("k".into(), "v".into())]))
            .unwrap();
        let mut sent = Vec::new();
        let mut x = 0x1234_5678u32;
        for k in 0..120u64 {
            let t = 1_000_000_000 + k * 10_000_000;
            let mut odom = Odometry {
                header: Header::new(t, "odom"),
                ..Default::default()
            };
            odom.pose.pose.position.x = k as f64;
            let mut put = |w: &mut TrialWriter<_>, topic: &str, ty: &str, data: Vec<u8>| {
                let id = w.channel(topic, ty).unwrap();
                w.write_raw(id, t, t + 1, &data).unwrap();
                sent.push((topic.to_string(), t, t + 1, data));
            };
            put(&mut w, "/odom", Odometry::TYPE_NAME, odom.to_cdr());
            if k % 3 == 0 {
                let scan = LaserScan {
                    header: Header::new(t, "laser"),
                    ranges: (0..512).map(|i| (i + k) as f32 * 1e-2).collect(),
                    ..Default::default()
                };
                put(&mut w, "/scan", LaserScan::TYPE_NAME, scan.to_cdr());
                let data = (0..60_000)
                    .map(|_| {
                        x ^= x << 13;
                        x ^= x >> 17;
                        x ^= x << 5;
                        x as u8
                    })
                    .collect();
                let img = CompressedImage {
                    header: Header::new(t, "camera"),
                    format: "jpeg".into(),
                    data,
                };
                put(&mut w, IMAGE, CompressedImage::TYPE_NAME, img.to_cdr());
            }
            if k % 50 == 49 {
                w.flush().unwrap();
            }
        }
        w.attach("a.txt", "text/plain", b"attached", 5).unwrap();
        let bytes = w.finish().unwrap().into_inner();
        sent.sort();
        (bytes, sent)
    }

    fn read_back(bytes: &[u8]) -> (Messages, crate::read::Contents) {
        let mut got = Vec::new();
        let contents = read_bytes(bytes, |m| {
            got.push((
                m.channel.topic.clone(),
                m.log_time_ns,
                m.publish_time_ns,
                m.data.to_vec(),
            ))
        })
        .unwrap();
        got.sort();
        (got, contents)
    }

    /// Per chunk record in the data section: its `compression` field and the topics its
    /// message indexes name.
    fn chunk_compressions(bytes: &[u8]) -> Vec<(String, BTreeSet<String>)> {
        let summary = mcap::Summary::read(bytes).unwrap().unwrap();
        let topic = |id: u16| summary.channels[&id].topic.clone();
        let mut chunks: Vec<(String, BTreeSet<String>)> = Vec::new();
        let mut pos = rec::MAGIC.len();
        loop {
            let op = bytes[pos];
            let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
            let body = &bytes[pos + 9..pos + 9 + len];
            match mcap::parse_record(op, body).unwrap() {
                mcap::records::Record::Chunk { header, .. } => {
                    chunks.push((header.compression, BTreeSet::new()))
                }
                mcap::records::Record::MessageIndex(mi) => {
                    chunks.last_mut().unwrap().1.insert(topic(mi.channel_id));
                }
                mcap::records::Record::DataEnd(_) => break,
                _ => {}
            }
            pos += 9 + len;
        }
        // The summary's chunk indexes say the same, chunk by chunk.
        let indexed: Vec<String> = summary
            .chunk_indexes
            .iter()
            .map(|c| c.compression.clone())
            .collect();
        let recorded: Vec<String> = chunks.iter().map(|c| c.0.clone()).collect();
        assert_eq!(indexed, recorded);
        chunks
    }

    fn options(settings: &[&str]) -> WriterOptions {
        let mut o = WriterOptions::default();
        for s in settings {
            o.set_compression(s).unwrap();
        }
        o
    }

    /// Scans (zstd) and odometry (lz4) only, in 16 KiB chunks: no streamed chunk or other
    /// record drains the chunks in flight, so up to `compression_threads` are compressed at once.
    fn scans_only(compression_threads: usize) -> Vec<u8> {
        let mut options = WriterOptions {
            chunk_size_bytes: 16 * 1024,
            compression_threads,
            ..WriterOptions::default()
        };
        options.set_compression("/odom=lz4").unwrap();
        let mut w = TrialWriter::new(Cursor::new(Vec::new()), &options).unwrap();
        for k in 0..600u64 {
            let t = 1_000_000_000 + k * 10_000_000;
            let scan = LaserScan {
                header: Header::new(t, "laser"),
                ranges: (0..512)
                    .map(|i| ((i * 7 + k * 3) % 97) as f32 * 1e-2)
                    .collect(),
                ..Default::default()
            };
            w.write("/scan", t, &scan).unwrap();
            let mut odom = Odometry {
                header: Header::new(t, "odom"),
                ..Default::default()
            };
            odom.pose.pose.position.x = k as f64;
            w.write("/odom", t, &odom).unwrap();
        }
        w.finish().unwrap().into_inner()
    }

    #[test]
    fn chunks_compressed_at_once_give_the_same_file_as_one_at_a_time() {
        // The file depends only on what was written, not on how many chunks were in flight:
        // chunks are written in the order they were closed, whatever order they finish in.
        let one = scans_only(1);
        assert!(chunk_compressions(&one).len() > 100);
        for n in [2, 3, 8] {
            let other = scans_only(n);
            let first = one.iter().zip(&other).position(|(a, b)| a != b);
            assert!(
                other == one,
                "{n} compression threads: the file differs (lengths {} and {}, first at {first:?})",
                one.len(),
                other.len()
            );
        }
        let (rig_one, sent) = rig(&WriterOptions {
            compression_threads: 1,
            ..WriterOptions::default()
        });
        let (rig_four, _) = rig(&WriterOptions {
            compression_threads: 4,
            ..WriterOptions::default()
        });
        assert!(
            rig_four == rig_one,
            "the camera rig's file differs with 4 threads"
        );
        assert_eq!(read_back(&rig_four).0, sent);
    }

    #[test]
    fn every_message_reads_back_byte_for_byte_with_compression_per_topic() {
        for settings in [
            &[][..],
            &["/camera/image/compressed=lz4"][..],
            &["*=none"][..],
            &["*=lz4", "/scan=zstd"][..],
        ] {
            let (bytes, sent) = rig(&options(settings));
            let (got, contents) = read_back(&bytes);
            assert_eq!(contents.report.mode, ReadMode::Indexed, "{settings:?}");
            assert!(
                contents.report.is_intact(),
                "{settings:?}: {:?}",
                contents.report
            );
            assert_eq!(got.len(), 200, "{settings:?}");
            assert!(got == sent, "{settings:?}: messages differ");
            assert_eq!(contents.metadata_named("m").unwrap()["k"], "v");
            assert_eq!(
                contents.attachment_named("a.txt").unwrap().data,
                b"attached"
            );
            // Without its summary (a recorder killed after a flush) the linear scan finds the
            // same messages: schemas and channels precede the chunks that use them.
            let cut = &bytes[..last_chunk_end(&bytes)];
            let (linear, contents) = read_back(cut);
            assert_eq!(contents.report.mode, ReadMode::Linear, "{settings:?}");
            assert!(linear == sent, "{settings:?}: linear read differs");
        }
    }

    /// The offset just past the last message index before DataEnd (a file cut there is one
    /// whose writer was killed after its last flush).
    fn last_chunk_end(bytes: &[u8]) -> usize {
        let mut pos = rec::MAGIC.len();
        loop {
            let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
            if bytes[pos] == rec::DATA_END {
                return pos;
            }
            pos += 9 + len;
        }
    }

    #[test]
    fn chunk_records_carry_the_compression_configured_for_their_topics() {
        let expect = |settings: &[&str], image: &str, scan: &str| {
            let (bytes, _) = rig(&options(settings));
            let chunks = chunk_compressions(&bytes);
            assert!(chunks.len() >= 3, "{settings:?}: {chunks:?}");
            for (compression, topics) in &chunks {
                assert!(!topics.is_empty(), "{settings:?}: a chunk without messages");
                for t in topics {
                    let want = if t == IMAGE { image } else { scan };
                    assert_eq!(compression, want, "{settings:?}: chunk holding {t}");
                }
            }
            let seen: BTreeSet<&str> = chunks.iter().map(|c| c.0.as_str()).collect();
            assert_eq!(seen, BTreeSet::from([image, scan]), "{settings:?}");
        };
        // Default: JPEG bytes stored as they are, everything else zstd.
        expect(&[], "", "zstd");
        expect(&["/camera/image/compressed=lz4"], "lz4", "zstd");
        expect(&["*=lz4", "/camera/image/compressed=none"], "", "lz4");
    }

    #[test]
    fn ids_stop_at_u16_max_with_the_topic_named() {
        assert_eq!(next_id(0, "channels", "/a").unwrap(), 1);
        assert_eq!(next_id(65534, "channels", "/a").unwrap(), 65535);
        let e = next_id(65535, "channels", "/scan_65536")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/scan_65536") && e.contains("65535 channels"),
            "{e}"
        );
    }

    #[test]
    fn compression_settings_parse_or_say_what_is_expected() {
        let o = options(&["/a=lz4", "*=none"]);
        assert_eq!(o.compression_for("/a", "x/msg/Y"), ChunkCompression::Lz4);
        assert_eq!(o.compression_for("/b", "x/msg/Y"), ChunkCompression::None);
        let d = WriterOptions::default();
        assert_eq!(
            d.compression_for(IMAGE, "sensor_msgs/msg/CompressedImage"),
            ChunkCompression::None
        );
        assert_eq!(
            d.compression_for("/scan", "sensor_msgs/msg/LaserScan"),
            ChunkCompression::Zstd
        );
        for bad in ["/a", "/a=gzip", "=zstd", "/a=ZSTD"] {
            let e = WriterOptions::default().set_compression(bad).unwrap_err();
            assert!(e.to_string().contains("expected TOPIC=none"), "{bad}: {e}");
        }
    }
}
