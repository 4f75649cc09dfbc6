//! The one place that turns messages into bytes and back.
//!
//! # Frame layout
//! ```text
//! offset 0  magic  b"PEPR"
//! offset 4  protocol version, u32 little endian (PROTOCOL_VERSION)
//! offset 8  body: bincode 2 (serde) of protocol::Message, standard config
//!           (little endian, variable-length integers), at most MAX_BODY_BYTES
//! ```
//! The magic and version are checked before the body is decoded, so a frame from another protocol
//! version is recognised as such rather than as garbage. A frame must be consumed exactly: trailing
//! bytes are an error.
//!
//! The preference broadcast (the learner's hot message, `rows x cols` concentrations) has a
//! hand-written codec that produces and accepts exactly the bincode bytes (see [`prefs_fast`]):
//! varint `0` (variant `Preferences`), varint `agent`, varint `version`, the byte `kind`, varint
//! `rows`, varint `cols`, varint length `n`, then `n` little-endian f32. Bincode's varint: a value
//! below 251 is one byte; else byte 251, 252 or 253 followed by the value as u16, u32 or u64 little
//! endian. A body the fast decoder does not recognise in canonical form goes to bincode, so both
//! paths accept and refuse the same frames.
//!
//! Model snapshots are not bincode: their bytes travel as they are, framed by a fixed-size
//! [`SnapshotHeader`] built by [`snapshot_header`] and checked by [`verify_snapshot`].

use crate::protocol::{Message, ModelSnapshot, PROTOCOL_VERSION, ProtocolError, SnapshotHeader};

/// First four bytes of every frame.
pub const MAGIC: [u8; 4] = *b"PEPR";

/// Length of the envelope (magic + version) in front of the body.
pub const HEADER_LEN: usize = 8;

/// Largest body accepted by [`decode`] and produced by [`encode`] (64 MiB). Transports apply
/// tighter per-channel limits on top.
pub const MAX_BODY_BYTES: usize = 64 << 20;

/// Why bytes could not be turned into a message (or a message into bytes).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The frame ends before the envelope or the body is complete.
    #[error("truncated frame: {len} bytes")]
    Truncated {
        /// Length of the frame.
        len: usize,
    },
    /// The frame does not start with [`MAGIC`].
    #[error("bad magic {found:02x?}")]
    BadMagic {
        /// The first four bytes found.
        found: [u8; 4],
    },
    /// The frame was written by another protocol version.
    #[error("protocol version {found}, expected {expected}")]
    Version {
        /// Version in the envelope.
        found: u32,
        /// [`PROTOCOL_VERSION`].
        expected: u32,
    },
    /// The frame or body exceeds a size limit.
    #[error("frame of {len} bytes exceeds the limit of {max} bytes")]
    TooLarge {
        /// Size of the frame.
        len: usize,
        /// Limit.
        max: usize,
    },
    /// The body is not a valid encoding of a message.
    #[error("undecodable body: {0}")]
    Undecodable(String),
    /// The body decoded but bytes were left over.
    #[error("{extra} trailing bytes after the message")]
    TrailingBytes {
        /// Number of bytes left.
        extra: usize,
    },
    /// The message could not be encoded.
    #[error("cannot encode message: {0}")]
    Encode(String),
}

/// The fixed bincode configuration: standard (little endian, varint) with a size limit so that a
/// forged length cannot make the decoder allocate more than [`MAX_BODY_BYTES`].
fn config() -> bincode::config::Configuration<
    bincode::config::LittleEndian,
    bincode::config::Varint,
    bincode::config::Limit<MAX_BODY_BYTES>,
> {
    bincode::config::standard().with_limit::<MAX_BODY_BYTES>()
}

/// Encodes `msg` as one frame (envelope + body).
pub fn encode(msg: &Message) -> Result<Vec<u8>, WireError> {
    encode_with_version(msg, PROTOCOL_VERSION)
}

/// Encodes with an explicit protocol version in the envelope (tests use it to forge old frames).
pub fn encode_with_version(msg: &Message, version: u32) -> Result<Vec<u8>, WireError> {
    let mut frame = match msg {
        Message::Preferences(p) => Vec::with_capacity(HEADER_LEN + 32 + 4 * p.concentrations.len()),
        _ => Vec::with_capacity(256),
    };
    frame.extend_from_slice(&MAGIC);
    frame.extend_from_slice(&version.to_le_bytes());
    match msg {
        Message::Preferences(p) => prefs_fast::encode(p, &mut frame),
        _ => {
            bincode::serde::encode_into_std_write(msg, &mut frame, config())
                .map_err(|e| WireError::Encode(e.to_string()))?;
        }
    }
    let body = frame.len() - HEADER_LEN;
    if body > MAX_BODY_BYTES {
        return Err(WireError::TooLarge {
            len: frame.len(),
            max: MAX_BODY_BYTES + HEADER_LEN,
        });
    }
    Ok(frame)
}

/// Checks the envelope and returns the protocol version it names (without decoding the body).
pub fn peek_version(frame: &[u8]) -> Result<u32, WireError> {
    if frame.len() < HEADER_LEN {
        return Err(WireError::Truncated { len: frame.len() });
    }
    let mut magic = [0u8; 4];
    magic.copy_from_slice(&frame[..4]);
    if magic != MAGIC {
        return Err(WireError::BadMagic { found: magic });
    }
    let mut version = [0u8; 4];
    version.copy_from_slice(&frame[4..HEADER_LEN]);
    Ok(u32::from_le_bytes(version))
}

/// Decodes one frame: envelope first (magic, version), then the body, which must use every byte.
pub fn decode(frame: &[u8]) -> Result<Message, WireError> {
    let version = peek_version(frame)?;
    if version != PROTOCOL_VERSION {
        return Err(WireError::Version {
            found: version,
            expected: PROTOCOL_VERSION,
        });
    }
    let body = &frame[HEADER_LEN..];
    if body.len() > MAX_BODY_BYTES {
        return Err(WireError::TooLarge {
            len: frame.len(),
            max: MAX_BODY_BYTES + HEADER_LEN,
        });
    }
    if let Some(p) = prefs_fast::decode(body) {
        return Ok(Message::Preferences(p));
    }
    let (msg, used): (Message, usize) =
        bincode::serde::decode_from_slice(body, config()).map_err(|e| match e {
            bincode::error::DecodeError::UnexpectedEnd { .. } => {
                WireError::Truncated { len: frame.len() }
            }
            bincode::error::DecodeError::LimitExceeded => WireError::TooLarge {
                len: frame.len(),
                max: MAX_BODY_BYTES + HEADER_LEN,
            },
            other => WireError::Undecodable(other.to_string()),
        })?;
    if used != body.len() {
        return Err(WireError::TrailingBytes {
            extra: body.len() - used,
        });
    }
    Ok(msg)
}

/// The hand-written codec of [`Message::Preferences`] bodies (bincode-identical bytes; see the
/// module docs).
pub mod prefs_fast {
    use crate::protocol::Preferences;

    /// Index of `Message::Preferences` among the variants of `Message`.
    const VARIANT: u64 = 0;

    /// Appends bincode's varint encoding of `v`.
    fn put_varint(out: &mut Vec<u8>, v: u64) {
        if v < 251 {
            out.push(v as u8);
        } else if let Ok(v) = u16::try_from(v) {
            out.push(251);
            out.extend_from_slice(&v.to_le_bytes());
        } else if let Ok(v) = u32::try_from(v) {
            out.push(252);
            out.extend_from_slice(&v.to_le_bytes());
        } else {
            out.push(253);
            out.extend_from_slice(&v.to_le_bytes());
        }
    }

    /// Appends the body of `Message::Preferences(p)`.
    pub fn encode(p: &Preferences, out: &mut Vec<u8>) {
        put_varint(out, VARIANT);
        put_varint(out, u64::from(p.agent));
        put_varint(out, u64::from(p.version));
        out.push(p.kind);
        put_varint(out, u64::from(p.rows));
        put_varint(out, u64::from(p.cols));
        put_varint(out, p.concentrations.len() as u64);
        out.reserve(4 * p.concentrations.len());
        for c in &p.concentrations {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }

    /// A cursor over a body.
    struct Reader<'a> {
        rest: &'a [u8],
    }

    impl<'a> Reader<'a> {
        fn take(&mut self, n: usize) -> Option<&'a [u8]> {
            if self.rest.len() < n {
                return None;
            }
            let (head, tail) = self.rest.split_at(n);
            self.rest = tail;
            Some(head)
        }

        fn byte(&mut self) -> Option<u8> {
            self.take(1).map(|b| b[0])
        }

        /// A varint in canonical form (the shortest encoding) that fits in `max`.
        fn varint(&mut self, max: u64) -> Option<u64> {
            let v = match self.byte()? {
                b @ 0..=250 => u64::from(b),
                251 => {
                    let v = u64::from(u16::from_le_bytes(self.take(2)?.try_into().ok()?));
                    (v >= 251).then_some(v)?
                }
                252 => {
                    let v = u64::from(u32::from_le_bytes(self.take(4)?.try_into().ok()?));
                    (v > u64::from(u16::MAX)).then_some(v)?
                }
                253 => {
                    let v = u64::from_le_bytes(self.take(8)?.try_into().ok()?);
                    (v > u64::from(u32::MAX)).then_some(v)?
                }
                _ => return None,
            };
            (v <= max).then_some(v)
        }

        fn u32(&mut self) -> Option<u32> {
            u32::try_from(self.varint(u64::from(u32::MAX))?).ok()
        }
    }

    /// Decodes a `Message::Preferences` body in canonical form that uses every byte; `None` for
    /// anything else (another variant, a short or long body, a non-canonical varint), which the
    /// caller hands to bincode.
    pub fn decode(body: &[u8]) -> Option<Preferences> {
        let mut r = Reader { rest: body };
        if r.varint(u64::MAX)? != VARIANT {
            return None;
        }
        let agent = r.u32()?;
        let version = r.u32()?;
        let kind = r.byte()?;
        let rows = r.u32()?;
        let cols = r.u32()?;
        let n = usize::try_from(r.varint(u64::MAX)?).ok()?;
        if r.rest.len() != n.checked_mul(4)? {
            return None;
        }
        let concentrations = r
            .rest
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Some(Preferences {
            agent,
            version,
            kind,
            rows,
            cols,
            concentrations,
        })
    }
}

/// CRC-32 (IEEE) of snapshot bytes.
pub fn checksum(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

/// The header that goes with `snapshot`: protocol version, snapshot version, length, CRC-32.
pub fn snapshot_header(snapshot: &ModelSnapshot) -> SnapshotHeader {
    SnapshotHeader {
        protocol: PROTOCOL_VERSION,
        checksum: checksum(&snapshot.bytes),
        version: snapshot.version,
        len: snapshot.bytes.len() as u64,
    }
}

/// Checks received snapshot bytes against their header: protocol version, length, checksum.
/// A snapshot that fails is refused.
pub fn verify_snapshot(header: &SnapshotHeader, bytes: &[u8]) -> Result<(), ProtocolError> {
    if header.protocol != PROTOCOL_VERSION {
        return Err(ProtocolError::Version {
            found: header.protocol,
            expected: PROTOCOL_VERSION,
        });
    }
    if header.len != bytes.len() as u64 {
        return Err(ProtocolError::LengthMismatch {
            field: "snapshot".into(),
            expected: header.len,
            found: bytes.len() as u64,
        });
    }
    let found = checksum(bytes);
    if found != header.checksum {
        return Err(ProtocolError::Checksum {
            expected: header.checksum,
            found,
        });
    }
    Ok(())
}

/// Verifies `bytes` against `header` and copies them into a [`ModelSnapshot`].
pub fn open_snapshot(
    header: &SnapshotHeader,
    bytes: &[u8],
) -> Result<ModelSnapshot, ProtocolError> {
    open_snapshot_into(header, bytes, &mut None)
}

/// Copies received snapshot `bytes` (e.g. in shared memory) into private memory and verifies the
/// private copy against `header`, so the checksum covers exactly the bytes the receiver goes on
/// to use, whatever happens to the source afterwards.
///
/// `spare` is the buffer of a snapshot delivered before: when nobody else holds it any more
/// (`Arc::get_mut`) and it has the same length, it is overwritten in place instead of allocating
/// (a fresh allocation of tens of megabytes costs a page fault per 4 KiB page, several times the
/// copy itself). On success `spare` holds the new snapshot's buffer, ready for the next one.
///
/// Cost: one copy plus one CRC pass over the copy; into a recycled buffer `CHUNK` bytes at a
/// time, so the CRC reads each chunk from cache; a fresh buffer is allocated together with the
/// copy (one pass) and checked afterwards.
pub fn open_snapshot_into(
    header: &SnapshotHeader,
    bytes: &[u8],
    spare: &mut Option<std::sync::Arc<[u8]>>,
) -> Result<ModelSnapshot, ProtocolError> {
    /// Bytes copied and checksummed at a time (fits in L2, so the CRC reads the copy from cache).
    const CHUNK: usize = 256 << 10;
    if header.protocol != PROTOCOL_VERSION {
        return Err(ProtocolError::Version {
            found: header.protocol,
            expected: PROTOCOL_VERSION,
        });
    }
    if header.len != bytes.len() as u64 {
        return Err(ProtocolError::LengthMismatch {
            field: "snapshot".into(),
            expected: header.len,
            found: bytes.len() as u64,
        });
    }
    let recycled = spare.take().filter(|b| {
        b.len() == bytes.len()
            && std::sync::Arc::strong_count(b) == 1
            && std::sync::Arc::weak_count(b) == 0
    });
    let (buf, found) = match recycled {
        Some(mut buf) => {
            let mut hasher = crc32fast::Hasher::new();
            if let Some(dst) = std::sync::Arc::get_mut(&mut buf) {
                for (d, s) in dst.chunks_mut(CHUNK).zip(bytes.chunks(CHUNK)) {
                    d.copy_from_slice(s);
                    hasher.update(d);
                }
            }
            (buf, hasher.finalize())
        }
        None => {
            // A fresh buffer: allocate and copy in one go, then check the copy.
            let buf: std::sync::Arc<[u8]> = std::sync::Arc::from(bytes);
            let found = checksum(&buf);
            (buf, found)
        }
    };
    if found != header.checksum {
        *spare = Some(buf);
        return Err(ProtocolError::Checksum {
            expected: header.checksum,
            found,
        });
    }
    *spare = Some(std::sync::Arc::clone(&buf));
    Ok(ModelSnapshot {
        version: header.version,
        bytes: buf,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{
        Assignment, Counters, EpisodeHistory, EpisodeSummary, Heartbeat, PREF_KIND_REWARD,
        Preferences, Role, RoleState, Status, StatusEvent, StepRecord, Stop, StopReason,
    };

    fn samples() -> Vec<Message> {
        vec![
            Message::Preferences(Preferences {
                agent: 2,
                version: 9,
                kind: PREF_KIND_REWARD,
                rows: 1,
                cols: 4,
                concentrations: vec![1.0, 2.5, 3.0, 1e-3],
            }),
            Message::History(EpisodeHistory {
                agent: 1,
                episode: 4,
                actor: 0,
                steps: vec![StepRecord {
                    action: 3,
                    position: [0.5, 15.0],
                    category: 2,
                    map_changed: true,
                    prior_sample: vec![0, 63, 300],
                    post_sample: vec![1, 2, 65535],
                    prior_probs: None,
                    colour_shares: Some([0.1, 0.2, 0.7]),
                    efe: [-1.0, 0.0, 2.0, 1e9],
                }],
                summary: EpisodeSummary {
                    task_reward: 0.0,
                    decisions: 1,
                    planning_ms: 12.25,
                },
            }),
            Message::Assignment(Assignment {
                actor: 1,
                agents: vec![0, 5, 7],
                epoch: 2,
            }),
            Message::Stop(Stop {
                reason: StopReason::Failed("learner died".into()),
            }),
            Message::Heartbeat(Heartbeat {
                role: Role::Actor(3),
                pid: 4242,
                seq: u64::MAX,
                state: RoleState::Waiting,
                counters: Counters {
                    episodes_done: 1,
                    messages_received: 2,
                    messages_rejected: 3,
                    restarts: 4,
                },
            }),
            Message::Status(Status {
                role: Role::Learner,
                pid: 1,
                event: StatusEvent::EpisodeDone {
                    agent: 1,
                    episode: 4,
                },
                counters: Counters::default(),
            }),
        ]
    }

    #[test]
    fn every_message_round_trips() {
        for msg in samples() {
            let frame = encode(&msg).unwrap();
            assert_eq!(&frame[..4], b"PEPR");
            assert_eq!(peek_version(&frame).unwrap(), PROTOCOL_VERSION);
            assert_eq!(decode(&frame).unwrap(), msg, "{}", msg.kind());
        }
    }

    #[test]
    fn truncated_frames_are_refused() {
        for msg in samples() {
            let frame = encode(&msg).unwrap();
            for cut in [0, 3, HEADER_LEN - 1, HEADER_LEN, frame.len() - 1] {
                let err = decode(&frame[..cut]).unwrap_err();
                assert!(
                    matches!(err, WireError::Truncated { .. } | WireError::Undecodable(_)),
                    "{} cut at {cut}: {err:?}",
                    msg.kind()
                );
            }
        }
    }

    #[test]
    fn trailing_garbage_is_refused() {
        let mut frame = encode(&samples()[0]).unwrap();
        frame.extend_from_slice(&[0xde, 0xad]);
        assert_eq!(decode(&frame), Err(WireError::TrailingBytes { extra: 2 }));
    }

    #[test]
    fn wrong_magic_and_version_are_refused_before_the_body() {
        let msg = &samples()[2];
        let mut frame = encode(msg).unwrap();
        frame[0] = b'X';
        assert!(matches!(decode(&frame), Err(WireError::BadMagic { .. })));

        let old = encode_with_version(msg, PROTOCOL_VERSION + 1).unwrap();
        assert_eq!(
            decode(&old),
            Err(WireError::Version {
                found: PROTOCOL_VERSION + 1,
                expected: PROTOCOL_VERSION
            })
        );
        // A wrong version is reported as such even when the body is garbage.
        let mut garbage = old[..HEADER_LEN].to_vec();
        garbage.extend_from_slice(&[0xff; 16]);
        assert!(matches!(decode(&garbage), Err(WireError::Version { .. })));
    }

    #[test]
    fn garbage_body_is_undecodable() {
        let mut frame = MAGIC.to_vec();
        frame.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
        frame.extend_from_slice(&[0xff, 0xff, 0xff, 0xff, 0x0f]);
        assert!(matches!(
            decode(&frame),
            Err(WireError::Undecodable(_) | WireError::Truncated { .. })
        ));
    }

    #[test]
    fn forged_huge_length_does_not_allocate() {
        // Preferences with a concentrations length of 2^40 elements and no data.
        let mut frame = MAGIC.to_vec();
        frame.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
        frame.push(0); // variant Preferences
        frame.extend_from_slice(&[1, 1, 0, 1, 4]); // agent, version, kind, rows, cols
        frame.push(253); // u64 varint marker
        frame.extend_from_slice(&(1u64 << 40).to_le_bytes());
        let err = decode(&frame).unwrap_err();
        assert!(
            matches!(
                err,
                WireError::TooLarge { .. } | WireError::Truncated { .. }
            ),
            "{err:?}"
        );
    }

    fn bincode_body(msg: &Message) -> Vec<u8> {
        bincode::serde::encode_to_vec(msg, config()).unwrap()
    }

    #[test]
    fn fast_prefs_codec_matches_bincode() {
        let edges = [0u32, 1, 250, 251, 252, 65_535, 65_536, u32::MAX];
        for (i, &x) in edges.iter().enumerate() {
            let y = edges[(i + 3) % edges.len()];
            for len in [0usize, 1, 250, 251, 3200] {
                let p = Preferences {
                    agent: x,
                    version: y,
                    kind: (i % 3) as u8,
                    rows: y,
                    cols: x,
                    concentrations: (0..len).map(|j| j as f32 * 0.5 - 3.0).collect(),
                };
                let msg = Message::Preferences(p.clone());
                let mut fast = Vec::new();
                prefs_fast::encode(&p, &mut fast);
                let slow = bincode_body(&msg);
                assert_eq!(fast, slow, "agent {x} version {y} len {len}");
                assert_eq!(prefs_fast::decode(&slow), Some(p));
                let frame = encode(&msg).unwrap();
                assert_eq!(&frame[HEADER_LEN..], &slow[..]);
                assert_eq!(decode(&frame).unwrap(), msg);
            }
        }
    }

    #[test]
    fn fast_prefs_decoder_leaves_odd_bodies_to_bincode() {
        let msg = samples().remove(0);
        let body = bincode_body(&msg);
        // Truncated or padded: not recognised (bincode reports the error).
        assert_eq!(prefs_fast::decode(&body[..body.len() - 1]), None);
        let mut long = body.clone();
        long.push(0);
        assert_eq!(prefs_fast::decode(&long), None);
        // Another variant.
        assert_eq!(prefs_fast::decode(&bincode_body(&samples()[2])), None);
        // A non-canonical varint for `agent` (2 encoded as 251, 2, 0): bincode decides.
        let mut odd = vec![body[0], 251, 2, 0];
        odd.extend_from_slice(&body[2..]);
        assert_eq!(prefs_fast::decode(&odd), None);
        let mut frame = MAGIC.to_vec();
        frame.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
        frame.extend_from_slice(&odd);
        let via_bincode: Result<Message, _> = bincode::serde::decode_from_slice(&odd, config())
            .map(|(m, _)| m)
            .map_err(|e| e.to_string());
        match via_bincode {
            Ok(m) => assert_eq!(decode(&frame).unwrap(), m),
            Err(_) => assert!(decode(&frame).is_err()),
        }
    }

    #[test]
    fn open_snapshot_into_recycles_an_unshared_buffer_only() {
        let a = ModelSnapshot::new(1, vec![7u8; 1000]);
        let b = ModelSnapshot::new(2, (0..1000).map(|i| i as u8).collect::<Vec<u8>>());
        let mut spare = None;
        let got = open_snapshot_into(&snapshot_header(&a), &a.bytes, &mut spare).unwrap();
        assert_eq!(got, a);
        let first = std::sync::Arc::as_ptr(&got.bytes);
        // Still held by the receiver: a fresh buffer, the old bytes untouched.
        let got_b = open_snapshot_into(&snapshot_header(&b), &b.bytes, &mut spare).unwrap();
        assert_eq!(got_b, b);
        assert_eq!(got, a);
        assert_ne!(std::sync::Arc::as_ptr(&got_b.bytes), first);
        // Dropped by the receiver: the next snapshot of that size reuses its buffer.
        let second = std::sync::Arc::as_ptr(&got_b.bytes);
        drop(got_b);
        let got_a = open_snapshot_into(&snapshot_header(&a), &a.bytes, &mut spare).unwrap();
        assert_eq!(got_a, ModelSnapshot::new(1, vec![7u8; 1000]));
        assert_eq!(std::sync::Arc::as_ptr(&got_a.bytes), second);
        // A corrupt snapshot is refused and does not disturb what was delivered.
        let mut header = snapshot_header(&b);
        header.checksum ^= 1;
        assert!(matches!(
            open_snapshot_into(&header, &b.bytes, &mut spare),
            Err(ProtocolError::Checksum { .. })
        ));
        assert_eq!(got_a.bytes[0], 7);
        // A snapshot longer than one copy chunk is copied and checked completely.
        let big = ModelSnapshot::new(
            3,
            (0..700_000u32)
                .map(|i| (i % 251) as u8)
                .collect::<Vec<u8>>(),
        );
        let got = open_snapshot_into(&snapshot_header(&big), &big.bytes, &mut spare).unwrap();
        assert_eq!(got, big);
        let mut bad = big.bytes.to_vec();
        bad[600_000] ^= 4;
        assert!(open_snapshot_into(&snapshot_header(&big), &bad, &mut None).is_err());
    }

    #[test]
    fn snapshot_checksum_and_length() {
        let snap = ModelSnapshot::new(7, vec![1u8, 2, 3, 4, 5]);
        let header = snapshot_header(&snap);
        assert_eq!(header.len, 5);
        assert_eq!(open_snapshot(&header, &snap.bytes).unwrap(), snap);
        let mut bad = snap.bytes.to_vec();
        bad[2] ^= 1;
        assert!(matches!(
            verify_snapshot(&header, &bad),
            Err(ProtocolError::Checksum { .. })
        ));
        assert!(matches!(
            verify_snapshot(&header, &bad[..4]),
            Err(ProtocolError::LengthMismatch { .. })
        ));
        let old = SnapshotHeader {
            protocol: 0,
            ..header
        };
        assert!(matches!(
            verify_snapshot(&old, &snap.bytes),
            Err(ProtocolError::Version { .. })
        ));
    }
}
