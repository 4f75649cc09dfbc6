//! Content hashes: the sha256 of snapshots and checkpoints, and the short hashes in run ids,
//! snapshot names and cache keys. A leaf module (config, snapshots and run directories all
//! name it).

use sha2::{Digest, Sha256};

/// Lower-case hex of the sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// Lower-case hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The first 8 lower-case hex digits of the sha256 of `bytes`.
pub fn hash8(bytes: &[u8]) -> String {
    let mut h = sha256_hex(bytes);
    h.truncate(8);
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digests_are_the_known_sha256() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert_eq!(hash8(b"abc"), "ba7816bf");
    }
}
