//! Snapshot bytes: a world model's weights behind our own checked header.
//!
//! Layout (little endian), [`HEADER_LEN`] bytes of header then the payload:
//! ```text
//! offset  size  field
//!      0     8  magic  b"PEPRSSM\0"
//!      8     4  format version (u32, currently FORMAT_VERSION)
//!     12     4  flags (u32, 0)
//!     16    32  config hash: sha256 of the canonical text of (ModelConfig, InputDims)
//!     48     8  payload length (u64)
//!     56     4  crc32 of bytes 0..56 followed by the payload
//!     60     -  payload: burn ModuleRecord bytes (burnpack) of the model's parameters
//! ```
//! Decoding refuses truncated or over-long input, a wrong magic or version, a checksum
//! mismatch and a snapshot taken for another configuration, each with its own
//! [`SnapshotError`]. Files are written atomically (temporary file, fsync, rename).

use std::fs;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use sha2::{Digest, Sha256};

use super::config::ModelConfig;
use super::rssm::{EncoderKind, InputDims, Rssm};

/// The first eight bytes of every snapshot.
pub const MAGIC: [u8; 8] = *b"PEPRSSM\0";
/// The snapshot format this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Bytes before the payload.
pub const HEADER_LEN: usize = 60;

/// Why a snapshot was refused.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// Fewer bytes than the header or the header's payload length say.
    #[error("snapshot truncated: {got} bytes, expected {expected}")]
    Truncated {
        /// Bytes present.
        got: usize,
        /// Bytes the header announces (or the header length).
        expected: usize,
    },
    /// More bytes than the header's payload length say.
    #[error("snapshot has {extra} trailing bytes after the payload")]
    TrailingBytes {
        /// Bytes past the announced end.
        extra: usize,
    },
    /// Not a snapshot.
    #[error("not a Pepper snapshot (bad magic {found:02x?})")]
    BadMagic {
        /// The first eight bytes found.
        found: [u8; 8],
    },
    /// A format this code does not read.
    #[error("unsupported snapshot format version {found} (this build reads {FORMAT_VERSION})")]
    UnsupportedVersion {
        /// Version found in the header.
        found: u32,
    },
    /// The bytes were corrupted.
    #[error("snapshot checksum mismatch: header says {expected:08x}, bytes give {actual:08x}")]
    Checksum {
        /// Checksum in the header.
        expected: u32,
        /// Checksum of the bytes.
        actual: u32,
    },
    /// The snapshot was taken for a different model configuration or environment.
    #[error("snapshot is for config {found}, expected {expected}")]
    ConfigMismatch {
        /// Hex config hash the caller expects.
        expected: String,
        /// Hex config hash in the snapshot.
        found: String,
    },
    /// The expected configuration cannot be built.
    #[error(transparent)]
    Model(#[from] super::ModelError),
    /// burn refused the payload (format or parameter mismatch).
    #[error("snapshot payload refused: {0}")]
    Record(String),
    /// Reading or writing a snapshot file failed.
    #[error("snapshot file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The failure.
        source: std::io::Error,
    },
}

/// The parsed, checked header of a snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SnapshotHeader {
    /// Format version.
    pub version: u32,
    /// sha256 of the canonical configuration text.
    pub config_hash: [u8; 32],
    /// Payload length in bytes.
    pub payload_len: u64,
    /// crc32 over the header's first 56 bytes and the payload.
    pub checksum: u32,
}

/// Encoding and decoding of world-model snapshots.
pub struct Snapshot;

/// The canonical text hashed into a snapshot: every field of the model configuration and the
/// input sizes, in a fixed order. The input transform (`standardise`, `local_channels`) and the `skips` are
/// appended only when set, so the hashes of models without it are unchanged.
pub fn canonical_config(cfg: &ModelConfig, dims: &InputDims) -> String {
    let enc = match dims.encoder {
        EncoderKind::Mlp => "mlp",
        EncoderKind::Conv => "conv",
    };
    let mut extra = String::new();
    if cfg.standardise {
        extra.push_str(";standardise=1");
    }
    if let Some([c1, c2]) = cfg.local_channels {
        extra.push_str(&format!(";local={c1}x{c2}"));
    }
    if cfg.skips {
        extra.push_str(";skips=1");
    }
    let base = format!(
        "pepper-rssm/1;latent_vars={};latent_classes={};deter={};hidden={};embed={};ensemble={};\
         ensemble_hidden={};obs_shape={}x{}x{};num_actions={};reward_cats={};encoder={enc}",
        cfg.latent_vars,
        cfg.latent_classes,
        cfg.deter,
        cfg.hidden,
        cfg.embed,
        cfg.ensemble,
        cfg.ensemble_hidden,
        dims.obs_shape[0],
        dims.obs_shape[1],
        dims.obs_shape[2],
        dims.num_actions,
        dims.reward_cats,
    );
    base + &extra
}

/// sha256 of [`canonical_config`].
pub fn config_hash(cfg: &ModelConfig, dims: &InputDims) -> [u8; 32] {
    Sha256::digest(canonical_config(cfg, dims).as_bytes()).into()
}

fn crc(header56: &[u8], payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(header56);
    h.update(payload);
    h.finalize()
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

impl Snapshot {
    /// Serialises `model`'s parameters behind the header. The bytes are a pure function of the
    /// parameter values and ids, so equal models give equal bytes.
    pub fn encode(
        model: &Rssm,
        cfg: &ModelConfig,
        dims: InputDims,
    ) -> Result<Vec<u8>, SnapshotError> {
        let payload = model
            .valid()
            .into_record()
            .into_bytes()
            .map_err(|e| SnapshotError::Record(e.to_string()))?;
        let payload: &[u8] = &payload;
        let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
        out.extend_from_slice(&config_hash(cfg, &dims));
        out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
        let sum = crc(&out, payload);
        out.extend_from_slice(&sum.to_le_bytes());
        out.extend_from_slice(payload);
        Ok(out)
    }

    /// Parses and checks the header and checksum (not the configuration).
    pub fn header(bytes: &[u8]) -> Result<SnapshotHeader, SnapshotError> {
        if bytes.len() < HEADER_LEN {
            return Err(SnapshotError::Truncated {
                got: bytes.len(),
                expected: HEADER_LEN,
            });
        }
        let mut magic = [0u8; 8];
        magic.copy_from_slice(&bytes[..8]);
        if magic != MAGIC {
            return Err(SnapshotError::BadMagic { found: magic });
        }
        let version = u32_at(bytes, 8);
        if version != FORMAT_VERSION {
            return Err(SnapshotError::UnsupportedVersion { found: version });
        }
        let mut config_hash = [0u8; 32];
        config_hash.copy_from_slice(&bytes[16..48]);
        let mut len = [0u8; 8];
        len.copy_from_slice(&bytes[48..56]);
        let payload_len = u64::from_le_bytes(len);
        let have = (bytes.len() - HEADER_LEN) as u64;
        if have < payload_len {
            let expected = usize::try_from(payload_len)
                .unwrap_or(usize::MAX)
                .saturating_add(HEADER_LEN);
            return Err(SnapshotError::Truncated {
                got: bytes.len(),
                expected,
            });
        }
        if have > payload_len {
            return Err(SnapshotError::TrailingBytes {
                extra: (have - payload_len) as usize,
            });
        }
        let checksum = u32_at(bytes, 56);
        let actual = crc(&bytes[..56], &bytes[HEADER_LEN..]);
        if actual != checksum {
            return Err(SnapshotError::Checksum {
                expected: checksum,
                actual,
            });
        }
        Ok(SnapshotHeader {
            version,
            config_hash,
            payload_len,
            checksum,
        })
    }

    /// Checks `bytes` and loads them into a model built for (`cfg`, `dims`) on `device`
    /// (Flex or NdArray, without autodiff; call `.fork(&dev.autodiff())` to train further).
    pub fn decode(
        bytes: &[u8],
        cfg: &ModelConfig,
        dims: InputDims,
        device: &Device,
    ) -> Result<Rssm, SnapshotError> {
        let header = Self::header(bytes)?;
        let expected = config_hash(cfg, &dims);
        if header.config_hash != expected {
            return Err(SnapshotError::ConfigMismatch {
                expected: crate::digest::hex(&expected),
                found: crate::digest::hex(&header.config_hash),
            });
        }
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes[HEADER_LEN..].to_vec()))
            .map_err(|e| SnapshotError::Record(e.to_string()))?;
        let model = Rssm::new(cfg, dims, device)?;
        model
            .try_load_record(record)
            .map_err(|e| SnapshotError::Record(e.to_string()))
    }

    /// Writes `bytes` to `path` atomically: a temporary file in the same directory, fsync,
    /// rename over `path`, fsync of the directory. A crash leaves the old file or the new one,
    /// never half a snapshot.
    pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SnapshotError> {
        crate::rundir::write_atomic(path, bytes).map_err(|source| SnapshotError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads a snapshot file and decodes it (see [`Snapshot::decode`]).
    pub fn read_file(
        path: &Path,
        cfg: &ModelConfig,
        dims: InputDims,
        device: &Device,
    ) -> Result<Rssm, SnapshotError> {
        let bytes = fs::read(path).map_err(|source| SnapshotError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::decode(&bytes, cfg, dims, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::loss::tensor_values;
    use burn::tensor::{Tensor, TensorData};

    fn cfg() -> ModelConfig {
        ModelConfig {
            latent_vars: 3,
            latent_classes: 4,
            deter: 8,
            hidden: 6,
            embed: 5,
            ensemble: 2,
            ensemble_hidden: 7,
            encoder: None,
            standardise: false,
            local_channels: None,
            skips: false,
            prior_copy: None,
            map_vars: None,
            map_decoder: false,
            map_keep: false,
            change_input: false,
            plane_reward: false,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            agent_plane_posterior: false,
            imagine_modes: false,
            map_prior_bias: false,
            posterior_modes: false,
            imagine_reencode: false,
            image_gaussian_sd: None,
            pose_grid: None,
        }
    }

    fn dims() -> InputDims {
        InputDims {
            obs_shape: [5, 2, 3],
            num_actions: 4,
            reward_cats: 4,
            encoder: EncoderKind::Mlp,
        }
    }

    /// A fixed probe through every head: prior, posterior, decoder, reward, ensemble.
    fn outputs(m: &Rssm, dev: &Device) -> Vec<f32> {
        let obs = Tensor::<2>::from_data(
            TensorData::new((0..60).map(|i| (i % 2) as f32).collect(), [2, 30]),
            dev,
        );
        let h0 = Tensor::<2>::zeros([2, 8], dev);
        let s = Tensor::<2>::from_data(
            TensorData::new(
                (0..24).map(|i| (i % 4 == 1) as u8 as f32).collect(),
                [2, 12],
            ),
            dev,
        );
        let a = Tensor::<2>::from_data(
            TensorData::new(vec![1f32, 0., 0., 0., 0., 0., 1., 0.], [2, 4]),
            dev,
        );
        let h = m.img_step(h0, s.clone(), a.clone());
        let mut out = tensor_values(m.prior_logits(h.clone(), Some(s.clone())));
        out.extend(tensor_values(m.post_logits(h.clone(), m.encode(obs))));
        out.extend(tensor_values(m.decode_logits(h.clone(), s.clone())));
        out.extend(tensor_values(m.reward_logits(h.clone(), s.clone())));
        for p in m.ensemble_preds(h, s, a) {
            out.extend(tensor_values(p));
        }
        out
    }

    fn encoded() -> (Rssm, Vec<u8>) {
        let dev = Device::flex();
        let m = Rssm::with_seed(&cfg(), dims(), &dev, 11).unwrap();
        let bytes = Snapshot::encode(&m, &cfg(), dims()).unwrap();
        (m, bytes)
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let dev = Device::flex();
        let (m, bytes) = encoded();
        let back = Snapshot::decode(&bytes, &cfg(), dims(), &dev).unwrap();
        assert_eq!(Snapshot::encode(&back, &cfg(), dims()).unwrap(), bytes);
        let (a, b) = (outputs(&m, &dev), outputs(&back, &dev));
        assert_eq!(
            a.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            b.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        // Equal seeds give equal bytes.
        let again = Rssm::with_seed(&cfg(), dims(), &dev, 11).unwrap();
        assert_eq!(Snapshot::encode(&again, &cfg(), dims()).unwrap(), bytes);
    }

    #[test]
    fn every_corruption_is_refused() {
        let dev = Device::flex();
        let (_, bytes) = encoded();
        let decode = |b: &[u8]| Snapshot::decode(b, &cfg(), dims(), &dev);

        for cut in [0, 10, HEADER_LEN - 1, HEADER_LEN, bytes.len() - 1] {
            assert!(
                matches!(decode(&bytes[..cut]), Err(SnapshotError::Truncated { .. })),
                "cut {cut}"
            );
        }
        let mut long = bytes.clone();
        long.push(0);
        assert!(matches!(
            decode(&long),
            Err(SnapshotError::TrailingBytes { extra: 1 })
        ));

        let mut magic = bytes.clone();
        magic[0] ^= 0xff;
        assert!(matches!(
            decode(&magic),
            Err(SnapshotError::BadMagic { .. })
        ));

        let mut version = bytes.clone();
        version[8..12].copy_from_slice(&2u32.to_le_bytes());
        assert!(matches!(
            decode(&version),
            Err(SnapshotError::UnsupportedVersion { found: 2 })
        ));

        // A flipped byte anywhere in the payload or in the checked header fields.
        for at in [
            12,
            20,
            57,
            HEADER_LEN,
            HEADER_LEN + 100,
            bytes.len() / 2,
            bytes.len() - 1,
        ] {
            let mut flipped = bytes.clone();
            flipped[at] ^= 0x10;
            assert!(
                matches!(decode(&flipped), Err(SnapshotError::Checksum { .. })),
                "byte {at}"
            );
        }

        let other = ModelConfig { deter: 9, ..cfg() };
        assert!(matches!(
            Snapshot::decode(&bytes, &other, dims(), &dev),
            Err(SnapshotError::ConfigMismatch { .. })
        ));
        let other_dims = InputDims {
            num_actions: 3,
            ..dims()
        };
        assert!(matches!(
            Snapshot::decode(&bytes, &cfg(), other_dims, &dev),
            Err(SnapshotError::ConfigMismatch { .. })
        ));
    }

    #[test]
    fn files_are_written_atomically_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub").join("m.snapshot");
        let (m, bytes) = encoded();
        Snapshot::write_file(&path, &bytes).unwrap();
        Snapshot::write_file(&path, &bytes).unwrap();
        let names: Vec<_> = fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "no temporary file is left: {names:?}");
        let dev = Device::flex();
        let back = Snapshot::read_file(&path, &cfg(), dims(), &dev).unwrap();
        assert_eq!(outputs(&m, &dev), outputs(&back, &dev));
    }

    #[cfg(feature = "ndarray")]
    #[test]
    fn loading_onto_ndarray_gives_the_same_outputs() {
        let (m, bytes) = encoded();
        let nd = Device::ndarray();
        let back = Snapshot::decode(&bytes, &cfg(), dims(), &nd).unwrap();
        let a = outputs(&m, &Device::flex());
        let b = outputs(&back, &nd);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs()), "{x} vs {y}");
        }
    }
}
