//! The fieldcal bridge protocol: how a robot-side bridge pushes already-serialised CDR
//! messages to `fieldcal record --source tcp:HOST:PORT`. Sans IO: [`FrameDecoder`] takes bytes
//! in any split and yields frames; [`encode`] makes them. Specified in `docs/bridge-protocol.md`.
//!
//! ```text
//! frame   := magic "FCF1" | kind u8 | body_len u32 LE | body | crc u32 LE
//!            crc = CRC-32 (IEEE) of kind, body_len and body
//! kind 1  message    : topic str16 | type str16 | stamp_ns u64 | data bytes32
//! kind 2  metadata   : name str16 | json bytes32 (a JSON object of strings)
//! kind 3  attachment : name str16 | media_type str16 | data bytes32
//! kind 4  end        : empty body; the bridge is done
//! str16   := len u16 LE | UTF-8 bytes        bytes32 := len u32 LE | bytes
//! ```
//! A frame with a bad CRC or a malformed body is dropped and reported; the stream goes on.
//! Bytes that do not start with the magic are skipped up to the next magic and reported once.

use std::collections::BTreeMap;

/// Frame magic.
pub const MAGIC: &[u8; 4] = b"FCF1";
/// Largest body accepted (a 4K PNG is far below this).
pub const MAX_BODY_BYTES: u32 = 64 << 20;
const HEAD: usize = 4 + 1 + 4;

/// One decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Frame {
    Message {
        topic: String,
        type_name: String,
        stamp_ns: u64,
        data: Vec<u8>,
    },
    Metadata {
        name: String,
        map: BTreeMap<String, String>,
    },
    Attachment {
        name: String,
        media_type: String,
        data: Vec<u8>,
    },
    End,
}

/// A problem with the byte stream. All are recoverable: the decoder continues after them.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("{skipped} bytes without frame magic skipped")]
    Garbage { skipped: usize },
    #[error("frame body of {len} bytes exceeds the {MAX_BODY_BYTES}-byte limit; frame skipped")]
    TooLarge { len: u32 },
    #[error("frame CRC mismatch (kind {kind}, {len} bytes); frame dropped")]
    BadCrc { kind: u8, len: u32 },
    #[error("unknown frame kind {kind}; frame dropped")]
    UnknownKind { kind: u8 },
    #[error("malformed frame body (kind {kind}): {reason}; frame dropped")]
    Malformed { kind: u8, reason: String },
}

/// Encode one frame.
pub fn encode(frame: &Frame) -> Vec<u8> {
    let mut out = Vec::new();
    match frame {
        Frame::Message {
            topic,
            type_name,
            stamp_ns,
            data,
        } => encode_message_into(&mut out, topic, type_name, *stamp_ns, data),
        Frame::Metadata { name, map } => {
            let mut body = Vec::new();
            put_str16(&mut body, name);
            // A map of strings always serialises.
            put_bytes32(&mut body, &serde_json::to_vec(map).expect("string map"));
            frame_into(&mut out, 2, &body);
        }
        Frame::Attachment {
            name,
            media_type,
            data,
        } => {
            let mut body = Vec::new();
            put_str16(&mut body, name);
            put_str16(&mut body, media_type);
            put_bytes32(&mut body, data);
            frame_into(&mut out, 3, &body);
        }
        Frame::End => frame_into(&mut out, 4, &[]),
    }
    out
}

/// Append a message frame to `out` from borrowed parts ([`encode`] of a [`Frame::Message`]
/// without the owned frame or a second copy of `data`).
pub fn encode_message_into(
    out: &mut Vec<u8>,
    topic: &str,
    type_name: &str,
    stamp_ns: u64,
    data: &[u8],
) {
    let at = out.len();
    out.extend_from_slice(MAGIC);
    out.push(1);
    out.extend_from_slice(&[0; 4]);
    let body_at = out.len();
    put_str16(out, topic);
    put_str16(out, type_name);
    out.extend_from_slice(&stamp_ns.to_le_bytes());
    put_bytes32(out, data);
    finish_frame(out, at, body_at);
}

/// Append a frame of `kind` with `body` to `out`.
fn frame_into(out: &mut Vec<u8>, kind: u8, body: &[u8]) {
    let at = out.len();
    out.reserve(HEAD + body.len() + 4);
    out.extend_from_slice(MAGIC);
    out.push(kind);
    out.extend_from_slice(&[0; 4]);
    let body_at = out.len();
    out.extend_from_slice(body);
    finish_frame(out, at, body_at);
}

/// Patch the body length of the frame starting at `at` (body from `body_at` to the end) and
/// append its CRC.
fn finish_frame(out: &mut Vec<u8>, at: usize, body_at: usize) {
    let len = (out.len() - body_at) as u32;
    out[at + 5..at + 9].copy_from_slice(&len.to_le_bytes());
    let crc = crc32fast::hash(&out[at + 4..]);
    out.extend_from_slice(&crc.to_le_bytes());
}

fn put_str16(out: &mut Vec<u8>, s: &str) {
    let b = &s.as_bytes()[..s.len().min(u16::MAX as usize)];
    out.extend_from_slice(&(b.len() as u16).to_le_bytes());
    out.extend_from_slice(b);
}

fn put_bytes32(out: &mut Vec<u8>, b: &[u8]) {
    out.extend_from_slice(&(b.len() as u32).to_le_bytes());
    out.extend_from_slice(b);
}

/// Incremental decoder. Feed bytes with [`FrameDecoder::push`], take frames with
/// [`FrameDecoder::next_frame`] until it returns `None`.
#[derive(Default)]
pub struct FrameDecoder {
    buf: Vec<u8>,
    start: usize,
}

impl FrameDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, bytes: &[u8]) {
        if self.start > 0 && self.start * 2 > self.buf.len() {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes held that do not yet form a frame.
    pub fn pending(&self) -> usize {
        self.buf.len() - self.start
    }

    pub fn next_frame(&mut self) -> Option<Result<Frame, FrameError>> {
        let avail = &self.buf[self.start..];
        if avail.len() < MAGIC.len() {
            return None;
        }
        if &avail[..4] != MAGIC {
            // Skip to the next possible magic; keep a partial magic at the end.
            let skip = find_magic(&avail[1..])
                .map(|i| i + 1)
                .unwrap_or(avail.len().saturating_sub(3).max(1));
            self.start += skip;
            return Some(Err(FrameError::Garbage { skipped: skip }));
        }
        if avail.len() < HEAD {
            return None;
        }
        let kind = avail[4];
        let len = u32::from_le_bytes(avail[5..9].try_into().expect("4 bytes"));
        if len > MAX_BODY_BYTES {
            self.start += 4; // treat as garbage from here on: resync on the next magic
            return Some(Err(FrameError::TooLarge { len }));
        }
        let total = HEAD + len as usize + 4;
        if avail.len() < total {
            return None;
        }
        let crc = u32::from_le_bytes(avail[total - 4..total].try_into().expect("4 bytes"));
        if crc32fast::hash(&avail[4..total - 4]) != crc {
            // The length may be what is damaged: resync on the next magic rather than trust it.
            self.start += 4;
            return Some(Err(FrameError::BadCrc { kind, len }));
        }
        let body = &avail[HEAD..HEAD + len as usize];
        let frame = parse_body(kind, body);
        self.start += total;
        Some(frame)
    }
}

fn find_magic(hay: &[u8]) -> Option<usize> {
    hay.windows(4).position(|w| w == MAGIC)
}

struct Cursor<'a> {
    b: &'a [u8],
    kind: u8,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], FrameError> {
        if self.b.len() < n {
            return Err(FrameError::Malformed {
                kind: self.kind,
                reason: format!("{what} runs past the end of the body"),
            });
        }
        let (h, t) = self.b.split_at(n);
        self.b = t;
        Ok(h)
    }
    fn str16(&mut self, what: &str) -> Result<String, FrameError> {
        let n = u16::from_le_bytes(self.take(2, what)?.try_into().expect("2 bytes")) as usize;
        let bytes = self.take(n, what)?;
        String::from_utf8(bytes.to_vec()).map_err(|_| FrameError::Malformed {
            kind: self.kind,
            reason: format!("{what} is not UTF-8"),
        })
    }
    fn bytes32(&mut self, what: &str) -> Result<Vec<u8>, FrameError> {
        let n = u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")) as usize;
        Ok(self.take(n, what)?.to_vec())
    }
    fn u64(&mut self, what: &str) -> Result<u64, FrameError> {
        Ok(u64::from_le_bytes(
            self.take(8, what)?.try_into().expect("8 bytes"),
        ))
    }
    fn done(&self) -> Result<(), FrameError> {
        if self.b.is_empty() {
            Ok(())
        } else {
            Err(FrameError::Malformed {
                kind: self.kind,
                reason: format!("{} trailing bytes", self.b.len()),
            })
        }
    }
}

fn parse_body(kind: u8, body: &[u8]) -> Result<Frame, FrameError> {
    let mut c = Cursor { b: body, kind };
    let frame = match kind {
        1 => {
            let topic = c.str16("topic")?;
            let type_name = c.str16("type")?;
            let stamp_ns = c.u64("stamp_ns")?;
            let data = c.bytes32("data")?;
            if topic.is_empty() || !topic.starts_with('/') {
                return Err(FrameError::Malformed {
                    kind,
                    reason: format!("topic `{topic}` must start with `/`"),
                });
            }
            Frame::Message {
                topic,
                type_name,
                stamp_ns,
                data,
            }
        }
        2 => {
            let name = c.str16("name")?;
            let json = c.bytes32("json")?;
            let map: BTreeMap<String, String> =
                serde_json::from_slice(&json).map_err(|e| FrameError::Malformed {
                    kind,
                    reason: format!("metadata json: {e}"),
                })?;
            Frame::Metadata { name, map }
        }
        3 => {
            let name = c.str16("name")?;
            let media_type = c.str16("media_type")?;
            let data = c.bytes32("data")?;
            Frame::Attachment {
                name,
                media_type,
                data,
            }
        }
        4 => Frame::End,
        other => return Err(FrameError::UnknownKind { kind: other }),
    };
    c.done()?;
    Ok(frame)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(i: u64) -> Frame {
        Frame::Message {
            topic: "/scan".into(),
            type_name: "sensor_msgs/msg/LaserScan".into(),
            stamp_ns: i,
            data: vec![i as u8; 10],
        }
    }

    fn decode_all(bytes: &[u8], split: usize) -> (Vec<Frame>, Vec<FrameError>) {
        let mut d = FrameDecoder::new();
        let (mut ok, mut err) = (vec![], vec![]);
        for piece in bytes.chunks(split.max(1)) {
            d.push(piece);
            while let Some(r) = d.next_frame() {
                match r {
                    Ok(f) => ok.push(f),
                    Err(e) => err.push(e),
                }
            }
        }
        (ok, err)
    }

    #[test]
    fn frames_survive_any_split() {
        let mut bytes = Vec::new();
        let frames: Vec<Frame> = (0..5).map(msg).chain([Frame::End]).collect();
        for f in &frames {
            bytes.extend(encode(f));
        }
        for split in [1, 3, 7, 64, 10_000] {
            let (ok, err) = decode_all(&bytes, split);
            assert_eq!(ok, frames, "split {split}");
            assert!(err.is_empty());
        }
    }

    #[test]
    fn bad_crc_garbage_and_oversize_are_reported_and_skipped() {
        let mut bytes = encode(&msg(1));
        let mut bad = encode(&msg(2));
        let n = bad.len();
        bad[n - 6] ^= 0xff; // data byte: CRC fails
        bytes.extend(&bad);
        bytes.extend(b"garbage!");
        let mut huge = encode(&msg(3));
        huge[5..9].copy_from_slice(&(MAX_BODY_BYTES + 1).to_le_bytes());
        bytes.extend(&huge[..20]);
        bytes.extend(encode(&msg(4)));
        let (ok, err) = decode_all(&bytes, 5);
        assert_eq!(ok, vec![msg(1), msg(4)]);
        assert!(
            err.iter().any(|e| matches!(e, FrameError::BadCrc { .. })),
            "{err:?}"
        );
        assert!(
            err.iter().any(|e| matches!(e, FrameError::Garbage { .. })),
            "{err:?}"
        );
        assert!(
            err.iter().any(|e| matches!(e, FrameError::TooLarge { .. })),
            "{err:?}"
        );
    }

    #[test]
    fn malformed_bodies_name_the_field() {
        let mut f = encode(&Frame::Metadata {
            name: "fieldcal.trial".into(),
            map: BTreeMap::new(),
        });
        // Claim a json length longer than the body, and fix the CRC so only the body is wrong.
        let json_len_at = 9 + 2 + "fieldcal.trial".len();
        f[json_len_at..json_len_at + 4].copy_from_slice(&1000u32.to_le_bytes());
        let n = f.len();
        let crc = crc32fast::hash(&f[4..n - 4]);
        f[n - 4..].copy_from_slice(&crc.to_le_bytes());
        let (ok, err) = decode_all(&f, 100);
        assert!(ok.is_empty());
        assert!(
            matches!(&err[..], [FrameError::Malformed { kind: 2, reason }] if reason.contains("json")),
            "{err:?}"
        );
    }
}
