//! The recorder behind `fieldcal record`: sources push items into a bounded queue, one writer
//! drains it into MCAP.
//!
//! - Backpressure: a full queue blocks the source for up to `block_timeout`; past that the item
//!   is dropped and counted per topic (never silently).
//! - Crash safety: the open chunk is closed and handed to the OS at least every
//!   `flush_interval` (≤ 1 s), so a SIGKILL loses at most that much. A stop request (SIGINT,
//!   SIGTERM, end of the source) drains the queue and closes the file with its summary.
//! - Split by size or duration: each part repeats the trial metadata and attachments.

use std::collections::BTreeMap;
use std::io::Read;
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, SendTimeoutError, Sender};

use crate::frame::{Frame, FrameDecoder};
use crate::trial::{TrialMetadata, METADATA_NAME};
use crate::write::{TrialWriter, WriterOptions};
use crate::{IngestError, Result};

/// One already-serialised message. `stamp_ns` is the acquisition time (header stamp); it is
/// written as the MCAP publish time, receive time as the log time.
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope {
    pub topic: String,
    pub type_name: String,
    pub stamp_ns: u64,
    pub data: Vec<u8>,
}

/// What a source produces.
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    Message(Envelope),
    Metadata {
        name: String,
        map: BTreeMap<String, String>,
    },
    Attachment {
        name: String,
        media_type: String,
        data: Vec<u8>,
    },
}

/// Where items come from. `run` returns when the source is exhausted or `stop` is set.
pub trait Source: Send {
    fn describe(&self) -> String;
    fn run(&mut self, sink: &Sink, stop: &AtomicBool) -> Result<()>;
}

/// Counters for one topic.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TopicStats {
    pub type_name: String,
    pub received: u64,
    pub written: u64,
    pub dropped: u64,
    pub rejected: u64,
    pub bytes: u64,
}

/// Recorder state, as the status line and the final summary show it.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Status {
    pub elapsed_s: f64,
    pub topics: BTreeMap<String, TopicStats>,
    pub bytes_written: u64,
    pub files: Vec<PathBuf>,
    pub queue_len: usize,
    pub frame_errors: u64,
    pub last_problem: Option<String>,
}

impl Status {
    pub fn dropped(&self) -> u64 {
        self.topics.values().map(|t| t.dropped).sum()
    }
    pub fn written(&self) -> u64 {
        self.topics.values().map(|t| t.written).sum()
    }
    /// One status line: per-topic counts and rates, bytes, drops.
    pub fn line(&self, rates_hz: &BTreeMap<String, f64>) -> String {
        let mut s = format!("{:>6.1}s", self.elapsed_s);
        for (topic, t) in &self.topics {
            s.push_str(&format!(
                "  {topic} {} ({:.0} Hz)",
                t.written,
                rates_hz.get(topic).copied().unwrap_or(0.0)
            ));
        }
        s.push_str(&format!(
            "  | {:.2} MB written | dropped {} | queue {}",
            self.bytes_written as f64 / 1e6,
            self.dropped(),
            self.queue_len
        ));
        if self.frame_errors > 0 {
            s.push_str(&format!(" | frame errors {}", self.frame_errors));
        }
        s
    }
}

/// The sending half handed to sources.
#[derive(Clone)]
pub struct Sink {
    tx: Sender<(u64, Item)>,
    status: Arc<Mutex<Status>>,
    block_timeout: Duration,
    /// Payload bytes in the queue, and the most it may hold (see [`RecorderOptions`]).
    queued_bytes: Arc<AtomicU64>,
    queue_bytes: u64,
}

/// Payload bytes of an item, as counted against [`RecorderOptions::queue_bytes`].
fn payload_bytes(item: &Item) -> u64 {
    match item {
        Item::Message(e) => e.data.len() as u64,
        Item::Attachment { data, .. } => data.len() as u64,
        Item::Metadata { .. } => 0,
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Sink {
    /// Queue an item, stamping its receive time. Returns false if it was dropped (queue full
    /// past the block timeout, or the recorder has stopped); drops are counted.
    pub fn send(&self, item: Item) -> bool {
        if let Item::Message(e) = &item {
            let mut st = self.status.lock().expect("status lock");
            let t = st.topics.entry(e.topic.clone()).or_default();
            t.received += 1;
            if t.type_name.is_empty() {
                t.type_name = e.type_name.clone();
            }
        }
        let topic = match &item {
            Item::Message(e) => Some(e.topic.clone()),
            _ => None,
        };
        let drop_it = |st: &Mutex<Status>| {
            let mut st = st.lock().expect("status lock");
            if let Some(topic) = &topic {
                st.topics.entry(topic.clone()).or_default().dropped += 1;
            }
            false
        };
        // The byte budget first: an item waits (up to the block timeout) until the writer
        // has taken enough bytes out; one item is always let into an empty queue, however
        // large.
        let deadline = Instant::now() + self.block_timeout;
        let bytes = payload_bytes(&item);
        loop {
            let queued = self.queued_bytes.load(Ordering::Acquire);
            if queued == 0 || queued.saturating_add(bytes) <= self.queue_bytes {
                if self
                    .queued_bytes
                    .compare_exchange(queued, queued + bytes, Ordering::AcqRel, Ordering::Acquire)
                    .is_ok()
                {
                    break;
                }
                continue;
            }
            if Instant::now() >= deadline {
                return drop_it(&self.status);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let wait = deadline.saturating_duration_since(Instant::now());
        match self.tx.send_timeout((now_ns(), item), wait) {
            Ok(()) => true,
            Err(SendTimeoutError::Timeout(_)) | Err(SendTimeoutError::Disconnected(_)) => {
                self.queued_bytes.fetch_sub(bytes, Ordering::AcqRel);
                drop_it(&self.status)
            }
        }
    }

    /// Report a non-fatal problem of the source (a bad frame, a refused connection).
    pub fn problem(&self, what: String) {
        let mut st = self.status.lock().expect("status lock");
        st.frame_errors += 1;
        st.last_problem = Some(what);
    }
}

/// How to record.
#[derive(Debug, Clone)]
pub struct RecorderOptions {
    pub out: PathBuf,
    pub writer: WriterOptions,
    /// Items the queue between source and writer holds at most.
    pub queue_capacity: usize,
    /// Payload bytes the queue holds at most (camera frames fill memory long before 4096
    /// items do); a source blocks beyond either bound, up to `block_timeout`, then drops.
    pub queue_bytes: u64,
    pub block_timeout: Duration,
    /// At most 1 s (crash safety).
    pub flush_interval: Duration,
    pub split_bytes: Option<u64>,
    pub split_duration: Option<Duration>,
    /// Trial metadata given on the command line; written first in every part.
    pub metadata: Option<TrialMetadata>,
}

impl RecorderOptions {
    pub fn new(out: impl Into<PathBuf>) -> Self {
        RecorderOptions {
            out: out.into(),
            writer: WriterOptions::default(),
            queue_capacity: 4096,
            queue_bytes: 256 << 20,
            block_timeout: Duration::from_millis(200),
            flush_interval: Duration::from_millis(500),
            split_bytes: None,
            split_duration: None,
            metadata: None,
        }
    }

    fn part_path(&self, part: usize) -> PathBuf {
        if self.split_bytes.is_none() && self.split_duration.is_none() {
            return self.out.clone();
        }
        let stem = self
            .out
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("recording");
        let dir = self.out.parent().unwrap_or(Path::new(""));
        dir.join(format!("{stem}_{part:03}.mcap"))
    }
}

/// The open output file and what every new part must repeat.
struct Output {
    writer: Option<TrialWriter<std::io::BufWriter<std::fs::File>>>,
    part: usize,
    opened_at: Instant,
    bytes_before: u64,
    header_items: Vec<Item>,
}

/// Record from `source` until it ends or `stop` is set. `on_status` is called about once a
/// second and once at the end. Returns the final status.
pub fn record(
    mut source: Box<dyn Source>,
    opts: &RecorderOptions,
    stop: Arc<AtomicBool>,
    mut on_status: impl FnMut(&Status),
) -> Result<Status> {
    if opts.flush_interval > Duration::from_secs(1) {
        return Err(IngestError::Recorder(
            "flush interval above 1 s breaks the crash-safety promise".into(),
        ));
    }
    let (tx, rx) = bounded::<(u64, Item)>(opts.queue_capacity.max(1));
    let status = Arc::new(Mutex::new(Status::default()));
    let queued_bytes = Arc::new(AtomicU64::new(0));
    let sink = Sink {
        tx,
        status: status.clone(),
        block_timeout: opts.block_timeout,
        queued_bytes: queued_bytes.clone(),
        queue_bytes: opts.queue_bytes,
    };
    let started = Instant::now();
    let mut out = Output {
        writer: None,
        part: 0,
        opened_at: started,
        bytes_before: 0,
        header_items: Vec::new(),
    };
    if let Some(md) = &opts.metadata {
        out.header_items.push(Item::Metadata {
            name: METADATA_NAME.into(),
            map: md.to_map(),
        });
    }
    open_part(opts, &mut out, &status)?;

    let source_stop = stop.clone();
    let source_thread = std::thread::Builder::new()
        .name("fieldcal-source".into())
        .spawn(move || {
            let r = source.run(&sink, &source_stop);
            drop(sink);
            r
        })
        .map_err(|e| IngestError::Recorder(format!("cannot start source thread: {e}")))?;

    let result = drain(
        &rx,
        &queued_bytes,
        opts,
        &mut out,
        &status,
        started,
        &mut on_status,
    );
    // Whatever happened, stop the source and close the file cleanly.
    stop.store(true, Ordering::SeqCst);
    while rx.try_recv().is_ok() {}
    let source_result = source_thread
        .join()
        .map_err(|_| IngestError::Recorder("source thread panicked".into()))?;
    let path = opts.part_path(out.part);
    if let Some(w) = out.writer.take() {
        // After a failed write (a full disk) closing fails too; the write's error is the one
        // that says what happened.
        let closed = w.finish();
        if result.is_ok() {
            closed.map_err(|e| out_of_space(e, &path))?;
        }
    }
    let mut final_status = status.lock().expect("status lock").clone();
    final_status.elapsed_s = started.elapsed().as_secs_f64();
    final_status.queue_len = 0;
    on_status(&final_status);
    result.map_err(|e| out_of_space(e, &path))?;
    source_result?;
    Ok(final_status)
}

fn open_part(opts: &RecorderOptions, out: &mut Output, status: &Mutex<Status>) -> Result<()> {
    if let Some(w) = out.writer.take() {
        out.bytes_before += w.bytes_written();
        w.finish()?;
        out.part += 1;
    }
    let path = opts.part_path(out.part);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| IngestError::io(dir, e))?;
    }
    let mut w = TrialWriter::create(&path, &opts.writer)?;
    for item in &out.header_items {
        write_item(&mut w, item, now_ns())?;
    }
    w.flush()?;
    out.writer = Some(w);
    out.opened_at = Instant::now();
    status.lock().expect("status lock").files.push(path);
    Ok(())
}

/// A write that failed because the disk is full or the file-size limit was reached, said in
/// those words with the file and what it still holds; any other error as it was.
fn out_of_space(e: IngestError, path: &std::path::Path) -> IngestError {
    let io = match &e {
        IngestError::Io { source, .. } | IngestError::Stream(source) => Some(source),
        IngestError::McapWrite(mcap::McapError::Io(source)) => Some(source),
        _ => None,
    };
    let Some(cause) = io.and_then(crate::error::out_of_space_cause) else {
        return e;
    };
    IngestError::Recorder(format!(
        "recording stopped: writing {} failed: {cause}. The file keeps every message up to the \
         last flush (at most 1 s before); `fieldcal inspect` reads it",
        path.display()
    ))
}

fn write_item(
    w: &mut TrialWriter<std::io::BufWriter<std::fs::File>>,
    item: &Item,
    log_time_ns: u64,
) -> Result<()> {
    match item {
        Item::Metadata { name, map } => w.write_metadata(name, map.clone()),
        Item::Attachment {
            name,
            media_type,
            data,
        } => w.attach(name, media_type, data, log_time_ns),
        Item::Message(e) => {
            let id = w.channel(&e.topic, &e.type_name)?;
            w.write_raw(id, log_time_ns, e.stamp_ns, &e.data)
        }
    }
}

fn drain(
    rx: &Receiver<(u64, Item)>,
    queued_bytes: &AtomicU64,
    opts: &RecorderOptions,
    out: &mut Output,
    status: &Mutex<Status>,
    started: Instant,
    on_status: &mut impl FnMut(&Status),
) -> Result<()> {
    let mut last_flush = Instant::now();
    let mut last_status = Instant::now();
    loop {
        let wait = opts
            .flush_interval
            .saturating_sub(last_flush.elapsed())
            .max(Duration::from_millis(1));
        match rx.recv_timeout(wait) {
            Ok((log_time_ns, item)) => {
                queued_bytes.fetch_sub(payload_bytes(&item), Ordering::AcqRel);
                let w = out.writer.as_mut().expect("a part is open while draining");
                match &item {
                    Item::Message(e) => {
                        // CDR payloads start with an encapsulation header: 00 01 (LE) or 00 00 (BE).
                        let valid_header = e.data.len() >= 4 && e.data[0] == 0 && e.data[1] <= 1;
                        let res = if valid_header {
                            write_item(w, &item, log_time_ns)
                        } else {
                            Err(IngestError::Decode {
                                topic: e.topic.clone(),
                                type_name: e.type_name.clone(),
                                reason: "payload has no CDR encapsulation header".into(),
                            })
                        };
                        let mut st = status.lock().expect("status lock");
                        let t = st.topics.entry(e.topic.clone()).or_default();
                        match res {
                            Ok(()) => {
                                t.written += 1;
                                t.bytes += e.data.len() as u64;
                            }
                            Err(
                                err @ (IngestError::UnknownType { .. }
                                | IngestError::Decode { .. }
                                | IngestError::Recorder(_)),
                            ) => {
                                t.rejected += 1;
                                st.last_problem = Some(err.to_string());
                            }
                            Err(err) => return Err(err),
                        }
                    }
                    Item::Metadata { .. } | Item::Attachment { .. } => {
                        write_item(w, &item, log_time_ns)?;
                        // The CLI's trial metadata wins over one relayed by the source.
                        let duplicate = matches!(&item, Item::Metadata { name, .. } if name == METADATA_NAME && opts.metadata.is_some());
                        if !duplicate {
                            out.header_items.push(item);
                        }
                    }
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => return Ok(()),
        }
        if last_flush.elapsed() >= opts.flush_interval {
            let w = out.writer.as_mut().expect("open part");
            w.flush()?;
            last_flush = Instant::now();
            let part_bytes = w.bytes_written();
            let split = opts.split_bytes.is_some_and(|b| part_bytes >= b)
                || opts
                    .split_duration
                    .is_some_and(|d| out.opened_at.elapsed() >= d);
            if split {
                open_part(opts, out, status)?;
            }
        }
        if last_status.elapsed() >= Duration::from_secs(1) {
            last_status = Instant::now();
            let snapshot = {
                let mut st = status.lock().expect("status lock");
                st.elapsed_s = started.elapsed().as_secs_f64();
                st.bytes_written =
                    out.bytes_before + out.writer.as_ref().map(|w| w.bytes_written()).unwrap_or(0);
                st.queue_len = rx.len();
                st.clone()
            };
            on_status(&snapshot);
        }
    }
}

/// `--source tcp:HOST:PORT`: listen and record what bridges push (see [`crate::frame`]).
pub struct TcpSource {
    listener: TcpListener,
    /// Stop once a bridge has sent its `End` frame (used by `publish` round trips and tests).
    pub stop_after_end: bool,
}

impl TcpSource {
    pub fn bind(addr: &str) -> Result<Self> {
        let addrs: Vec<_> = addr
            .to_socket_addrs()
            .map_err(|e| IngestError::Recorder(format!("tcp:{addr}: {e}")))?
            .collect();
        let listener = TcpListener::bind(&addrs[..])
            .map_err(|e| IngestError::Recorder(format!("tcp:{addr}: cannot listen: {e}")))?;
        listener.set_nonblocking(true)?;
        Ok(TcpSource {
            listener,
            stop_after_end: false,
        })
    }
    pub fn local_addr(&self) -> std::net::SocketAddr {
        self.listener
            .local_addr()
            .expect("bound listener has an address")
    }
}

impl Source for TcpSource {
    fn describe(&self) -> String {
        format!("tcp:{}", self.local_addr())
    }

    fn run(&mut self, sink: &Sink, stop: &AtomicBool) -> Result<()> {
        let ended = Arc::new(AtomicBool::new(false));
        std::thread::scope(|scope| {
            while !(stop.load(Ordering::SeqCst)
                || self.stop_after_end && ended.load(Ordering::SeqCst))
            {
                match self.listener.accept() {
                    Ok((stream, peer)) => {
                        let sink = sink.clone();
                        let ended = ended.clone();
                        scope.spawn(move || {
                            if let Err(e) = serve_bridge(stream, &sink, stop, &ended) {
                                sink.problem(format!("bridge {peer}: {e}"));
                            }
                        });
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    Err(e) => sink.problem(format!("accept: {e}")),
                }
            }
        });
        Ok(())
    }
}

fn serve_bridge(
    mut stream: TcpStream,
    sink: &Sink,
    stop: &AtomicBool,
    ended: &AtomicBool,
) -> Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_millis(100)))?;
    let mut decoder = FrameDecoder::new();
    let mut buf = vec![0u8; 256 * 1024];
    loop {
        if stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        match stream.read(&mut buf) {
            Ok(0) => {
                if decoder.pending() > 0 {
                    sink.problem(format!(
                        "connection closed inside a frame ({} bytes pending)",
                        decoder.pending()
                    ));
                }
                return Ok(());
            }
            Ok(n) => decoder.push(&buf[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue
            }
            Err(e) => return Err(e.into()),
        }
        while let Some(frame) = decoder.next_frame() {
            match frame {
                Ok(Frame::Message {
                    topic,
                    type_name,
                    stamp_ns,
                    data,
                }) => {
                    sink.send(Item::Message(Envelope {
                        topic,
                        type_name,
                        stamp_ns,
                        data,
                    }));
                }
                Ok(Frame::Metadata { name, map }) => {
                    sink.send(Item::Metadata { name, map });
                }
                Ok(Frame::Attachment {
                    name,
                    media_type,
                    data,
                }) => {
                    sink.send(Item::Attachment {
                        name,
                        media_type,
                        data,
                    });
                }
                Ok(Frame::End) => {
                    ended.store(true, Ordering::SeqCst);
                    return Ok(());
                }
                Err(e) => sink.problem(e.to_string()),
            }
        }
    }
}

/// A source that yields a fixed list of items, paced by their stamps at `speed` × real time
/// (`speed <= 0` means as fast as possible). Used by the simulator source and by tests.
pub struct ItemSource<I> {
    pub name: String,
    pub items: I,
    pub speed: f64,
}

impl<I: Iterator<Item = Item> + Send> Source for ItemSource<I> {
    fn describe(&self) -> String {
        self.name.clone()
    }
    fn run(&mut self, sink: &Sink, stop: &AtomicBool) -> Result<()> {
        let start = Instant::now();
        let mut first_stamp: Option<u64> = None;
        for item in self.items.by_ref() {
            if stop.load(Ordering::SeqCst) {
                break;
            }
            if let (Item::Message(e), true) = (&item, self.speed > 0.0) {
                let t0 = *first_stamp.get_or_insert(e.stamp_ns);
                let due = Duration::from_secs_f64(
                    e.stamp_ns.saturating_sub(t0) as f64 * 1e-9 / self.speed,
                );
                while let Some(wait) = due.checked_sub(start.elapsed()) {
                    if stop.load(Ordering::SeqCst) {
                        return Ok(());
                    }
                    std::thread::sleep(wait.min(Duration::from_millis(50)));
                }
            }
            sink.send(item);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(bytes: usize) -> Item {
        Item::Message(Envelope {
            topic: "/camera/image/compressed".into(),
            type_name: "sensor_msgs/msg/CompressedImage".into(),
            stamp_ns: 0,
            data: vec![0; bytes],
        })
    }

    /// What `drain` does with an item it takes: the bytes leave the budget.
    fn take(rx: &Receiver<(u64, Item)>, queued: &AtomicU64) -> u64 {
        let (_, item) = rx.recv().unwrap();
        let bytes = payload_bytes(&item);
        queued.fetch_sub(bytes, Ordering::AcqRel);
        bytes
    }

    #[test]
    fn the_queue_holds_at_most_its_byte_budget_then_blocks_then_drops() {
        let (tx, rx) = bounded(4096);
        let queued = Arc::new(AtomicU64::new(0));
        let sink = Sink {
            tx,
            status: Arc::new(Mutex::new(Status::default())),
            block_timeout: Duration::from_millis(20),
            queued_bytes: queued.clone(),
            queue_bytes: 1000,
        };
        // An empty queue takes any item, even one above the budget.
        assert!(sink.send(frame(1500)));
        assert_eq!(take(&rx, &queued), 1500);
        assert!(sink.send(frame(600)));
        // 600 + 600 > 1000: the source waits out its timeout, the frame is dropped and counted.
        assert!(!sink.send(frame(600)));
        assert!(sink.send(frame(400)));
        assert_eq!(queued.load(Ordering::Acquire), 1000);
        let status = sink.status.lock().unwrap().clone();
        let t = &status.topics["/camera/image/compressed"];
        assert_eq!((t.received, t.dropped), (4, 1));
        // A writer taking a frame out while the source waits lets the next one in.
        let slow = Sink {
            block_timeout: Duration::from_secs(5),
            ..sink.clone()
        };
        let taker = {
            let queued = queued.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(30));
                // The receiver goes back with the count: dropping it would close the queue.
                (take(&rx, &queued), rx)
            })
        };
        assert!(slow.send(frame(500)));
        assert_eq!(taker.join().unwrap().0, 600);
        assert_eq!(queued.load(Ordering::Acquire), 900);
    }
}
