//! Writing trial recordings: MCAP with profile `ros2`, `ros2msg` schemas, `cdr` messages,
//! zstd chunks, message indexes and a summary.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crate::msgs::RosMessage;
use crate::schema;
use crate::trial::{Environment, TrialMetadata, ENVIRONMENT_ATTACHMENT, METADATA_NAME};
use crate::{IngestError, Result};

/// Chunking and compression of a recording.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Target uncompressed chunk size; chunks are also closed on every [`TrialWriter::flush`].
    pub chunk_size_bytes: u64,
    /// zstd compression of chunks (on by default).
    pub zstd: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            chunk_size_bytes: 4 * 1024 * 1024,
            zstd: true,
        }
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

/// Writes one trial recording. Channels are registered on first use of a topic.
pub struct TrialWriter<W: Write + Seek> {
    inner: mcap::Writer<Counting<W>>,
    channels: HashMap<String, (u16, String)>,
    sequences: HashMap<u16, u32>,
    messages: u64,
    bytes: Arc<AtomicU64>,
}

impl TrialWriter<BufWriter<File>> {
    /// Create (truncate) `path` and write the MCAP header.
    pub fn create(path: &Path, options: &WriterOptions) -> Result<Self> {
        let file = File::create(path).map_err(|e| IngestError::io(path, e))?;
        TrialWriter::new(BufWriter::with_capacity(1 << 20, file), options)
    }
}

impl<W: Write + Seek> TrialWriter<W> {
    pub fn new(w: W, options: &WriterOptions) -> Result<Self> {
        let bytes = Arc::new(AtomicU64::new(0));
        let compression = if options.zstd {
            Some(mcap::Compression::Zstd)
        } else {
            None
        };
        let inner = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("fieldcal ", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .chunk_size(Some(options.chunk_size_bytes))
            .create(Counting {
                inner: w,
                bytes: bytes.clone(),
            })?;
        Ok(TrialWriter {
            inner,
            channels: HashMap::new(),
            sequences: HashMap::new(),
            messages: 0,
            bytes,
        })
    }

    /// Write the `fieldcal.trial` Metadata record.
    pub fn write_trial_metadata(&mut self, md: &TrialMetadata) -> Result<()> {
        self.write_metadata(METADATA_NAME, md.to_map())
    }

    /// Write any Metadata record.
    pub fn write_metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<()> {
        self.inner.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata: map,
        })?;
        Ok(())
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
        self.inner.attach(&mcap::Attachment {
            log_time: log_time_ns,
            create_time: log_time_ns,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: std::borrow::Cow::Borrowed(data),
        })?;
        Ok(())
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
        let text = schema::full_definition(type_name).ok_or_else(|| IngestError::UnknownType {
            topic: topic.to_string(),
            type_name: type_name.to_string(),
        })?;
        let schema_id = self
            .inner
            .add_schema(type_name, "ros2msg", text.as_bytes())?;
        let id = self
            .inner
            .add_channel(schema_id, topic, "cdr", &BTreeMap::new())?;
        self.channels
            .insert(topic.to_string(), (id, type_name.to_string()));
        Ok(id)
    }

    /// Write already-serialised CDR bytes.
    pub fn write_raw(
        &mut self,
        channel_id: u16,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let seq = self.sequences.entry(channel_id).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: *seq,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.inner.write_to_known_channel(&header, data)?;
        self.messages += 1;
        Ok(())
    }

    /// Encode and write a typed message; `log_time_ns` is receive time, `publish_time_ns` is
    /// set to the same value.
    pub fn write<M: RosMessage>(&mut self, topic: &str, log_time_ns: u64, msg: &M) -> Result<()> {
        let id = self.channel(topic, M::TYPE_NAME)?;
        self.write_raw(id, log_time_ns, log_time_ns, &msg.to_cdr())
    }

    /// Close the open chunk and hand everything to the OS: after this returns, a SIGKILL of
    /// the process loses nothing written so far.
    pub fn flush(&mut self) -> Result<()> {
        self.inner.flush()?;
        Ok(())
    }

    /// Bytes handed to the underlying writer so far (a chunk counts once it is closed).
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
        self.inner.finish()?;
        let mut counting = self.inner.into_inner();
        counting.flush()?;
        Ok(counting.inner)
    }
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
