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
    let mut frame = Vec::with_capacity(256);
    frame.extend_from_slice(&MAGIC);
    frame.extend_from_slice(&version.to_le_bytes());
    bincode::serde::encode_into_std_write(msg, &mut frame, config())
        .map_err(|e| WireError::Encode(e.to_string()))?;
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
    verify_snapshot(header, bytes)?;
    Ok(ModelSnapshot::new(header.version, bytes))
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
