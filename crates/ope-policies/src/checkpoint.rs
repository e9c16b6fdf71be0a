//! Compact binary checkpoints of policies: the one place that knows the binary encoding.
//!
//! A checkpoint is a 20-byte header followed by the policy's serde form encoded with bincode
//! 2 (standard configuration: little-endian, variable-length integers, f64 as its 8 bytes, so
//! parameters round-trip bit for bit):
//!
//! | bytes  | content |
//! |--------|---------|
//! | 0..8   | the magic bytes `BPSPOLCY` |
//! | 8..10  | format version, u16 little-endian ([`FORMAT_VERSION`]) |
//! | 10..12 | policy kind, u16 little-endian ([`PolicyKind::code`]) |
//! | 12..20 | payload length in bytes, u64 little-endian |
//! | 20..   | payload |
//!
//! Reading checks each field in turn and reports the first that is wrong: not a checkpoint, a
//! version this build does not read, another kind of policy, a truncated file, or a payload
//! that does not decode into a valid policy. Swapping bincode for another encoder (postcard)
//! touches only `encode` and `decode` below; a change of encoding bumps [`FORMAT_VERSION`].
//!
//! ```
//! use ope_policies::{checkpoint, SoftmaxTable};
//! let table = SoftmaxTable::new(2, 2, 1.0, vec![0.5, -0.5, 1.0, 2.0])?;
//! let bytes = checkpoint::to_bytes(&table)?;
//! assert_eq!(&bytes[..8], b"BPSPOLCY");
//! let restored: SoftmaxTable = checkpoint::from_bytes(&bytes)?;
//! assert_eq!(restored, table);
//! assert!(checkpoint::from_bytes::<SoftmaxTable>(&bytes[..bytes.len() - 1]).is_err());
//! # Ok::<(), ope_policies::Error>(())
//! ```

use std::path::Path;

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::{Error, GaussianMlp, Result, SoftmaxTable};

/// The first eight bytes of every checkpoint.
pub const MAGIC: &[u8; 8] = b"BPSPOLCY";

/// The checkpoint format version this build writes and reads.
pub const FORMAT_VERSION: u16 = 1;

/// The length of the header before the payload.
pub const HEADER_LEN: usize = 20;

/// The policy classes a checkpoint can hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum PolicyKind {
    /// A [`SoftmaxTable`].
    SoftmaxTable,
    /// A [`GaussianMlp`].
    GaussianMlp,
}

impl PolicyKind {
    /// The code stored in a checkpoint header.
    pub fn code(self) -> u16 {
        match self {
            Self::SoftmaxTable => 1,
            Self::GaussianMlp => 2,
        }
    }

    /// The kind with a header code, if any.
    pub fn from_code(code: u16) -> Option<Self> {
        match code {
            1 => Some(Self::SoftmaxTable),
            2 => Some(Self::GaussianMlp),
            _ => None,
        }
    }

    /// The kind's name, as in the `kind` field of JSON files.
    pub fn name(self) -> &'static str {
        match self {
            Self::SoftmaxTable => crate::softmax_table::SOFTMAX_TABLE_KIND,
            Self::GaussianMlp => crate::gaussian_mlp::GAUSSIAN_MLP_KIND,
        }
    }
}

/// A policy that can be stored in a checkpoint. Its serde form validates on deserialisation,
/// so a decoded policy is always a valid one.
pub trait Checkpoint: Serialize + DeserializeOwned {
    /// The kind written in the header.
    const KIND: PolicyKind;
}

impl Checkpoint for SoftmaxTable {
    const KIND: PolicyKind = PolicyKind::SoftmaxTable;
}

impl Checkpoint for GaussianMlp {
    const KIND: PolicyKind = PolicyKind::GaussianMlp;
}

/// The unvalidated serde form of a table has the same encoding as the table: writing one is
/// harmless (reading validates), and lets tools and tests produce files of any shape.
impl Checkpoint for crate::SoftmaxTableFile {
    const KIND: PolicyKind = PolicyKind::SoftmaxTable;
}

/// See the impl for [`crate::SoftmaxTableFile`].
impl Checkpoint for crate::GaussianMlpFile {
    const KIND: PolicyKind = PolicyKind::GaussianMlp;
}

fn encode<P: Serialize>(policy: &P) -> Result<Vec<u8>> {
    bincode::serde::encode_to_vec(policy, bincode::config::standard()).map_err(|e| Error::Payload {
        reason: e.to_string(),
    })
}

fn decode<P: DeserializeOwned>(payload: &[u8]) -> Result<P> {
    let (policy, read) = bincode::serde::decode_from_slice(payload, bincode::config::standard())
        .map_err(|e| Error::Payload {
            reason: match e {
                // The policy's own validation message, passed through serde.
                bincode::error::DecodeError::OtherString(message) => message,
                bincode::error::DecodeError::UnexpectedEnd { .. } => {
                    "the payload ends before the policy does".to_owned()
                }
                other => other.to_string(),
            },
        })?;
    if read != payload.len() {
        return Err(Error::Payload {
            reason: format!(
                "the payload holds {} bytes but the policy used only {read}",
                payload.len()
            ),
        });
    }
    Ok(policy)
}

/// The checkpoint of a policy, header included.
///
/// # Errors
/// [`Error::Payload`] if encoding fails (it does not for the policies of this crate).
pub fn to_bytes<P: Checkpoint>(policy: &P) -> Result<Vec<u8>> {
    let payload = encode(policy)?;
    let mut bytes = Vec::with_capacity(HEADER_LEN + payload.len());
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    bytes.extend_from_slice(&P::KIND.code().to_le_bytes());
    bytes.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&payload);
    Ok(bytes)
}

/// The header fields of a checkpoint, after checking magic bytes, version and length.
fn read_header(bytes: &[u8]) -> Result<(u16, &[u8])> {
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        if bytes.len() < MAGIC.len() && MAGIC.starts_with(bytes) {
            return Err(Error::Truncated {
                expected: HEADER_LEN,
                found: bytes.len(),
            });
        }
        return Err(Error::NotACheckpoint {
            expected: "BPSPOLCY",
        });
    }
    if bytes.len() < HEADER_LEN {
        return Err(Error::Truncated {
            expected: HEADER_LEN,
            found: bytes.len(),
        });
    }
    let u16_at = |i: usize| u16::from_le_bytes([bytes[i], bytes[i + 1]]);
    let version = u16_at(8);
    if version != FORMAT_VERSION {
        return Err(Error::UnsupportedVersion {
            found: version,
            supported: FORMAT_VERSION,
        });
    }
    let kind = u16_at(10);
    let mut length = [0; 8];
    length.copy_from_slice(&bytes[12..20]);
    let payload_len = u64::from_le_bytes(length);
    let payload = &bytes[HEADER_LEN..];
    if (payload.len() as u64) < payload_len {
        return Err(Error::Truncated {
            expected: usize::try_from(payload_len)
                .unwrap_or(usize::MAX)
                .saturating_add(HEADER_LEN),
            found: bytes.len(),
        });
    }
    if payload.len() as u64 > payload_len {
        return Err(Error::Payload {
            reason: format!(
                "{} bytes follow the {payload_len}-byte payload",
                payload.len() as u64 - payload_len
            ),
        });
    }
    Ok((kind, payload))
}

/// The kind of policy a checkpoint holds, after checking its header.
///
/// # Errors
/// As [`from_bytes`], for the header; [`Error::WrongKind`] for an unknown kind code.
pub fn peek_kind(bytes: &[u8]) -> Result<PolicyKind> {
    let (code, _) = read_header(bytes)?;
    PolicyKind::from_code(code).ok_or_else(|| Error::WrongKind {
        expected: "known",
        found: format!("unknown kind code {code}"),
    })
}

/// Reads a policy of type `P` from a checkpoint.
///
/// # Errors
/// [`Error::NotACheckpoint`] without the magic bytes, [`Error::UnsupportedVersion`],
/// [`Error::WrongKind`] for another kind of policy, [`Error::Truncated`] if the bytes end
/// before the header or the payload does, [`Error::Payload`] for a payload that does not
/// decode into a valid policy (including one with a wrong shape or a non-finite parameter).
pub fn from_bytes<P: Checkpoint>(bytes: &[u8]) -> Result<P> {
    let (code, payload) = read_header(bytes)?;
    if code != P::KIND.code() {
        return Err(Error::WrongKind {
            expected: P::KIND.name(),
            found: PolicyKind::from_code(code).map_or_else(
                || format!("unknown kind code {code}"),
                |k| k.name().to_owned(),
            ),
        });
    }
    decode(payload)
}

/// Writes the checkpoint of `policy` to `path`.
///
/// # Errors
/// [`Error::Io`] if the file cannot be written.
pub fn save<P: Checkpoint>(policy: &P, path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    let bytes = to_bytes(policy)?;
    std::fs::write(path, bytes).map_err(|source| Error::Io {
        action: "write",
        path: path.to_owned(),
        source,
    })
}

/// Reads a policy of type `P` from the checkpoint file at `path`.
///
/// # Errors
/// [`Error::Io`] if the file cannot be read, and the errors of [`from_bytes`].
pub fn load<P: Checkpoint>(path: impl AsRef<Path>) -> Result<P> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        action: "read",
        path: path.to_owned(),
        source,
    })?;
    from_bytes(&bytes)
}
