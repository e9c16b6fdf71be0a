//! Compact binary checkpoints of policies: the one place that knows the binary encoding.
//!
//! A checkpoint is a 24-byte header followed by the policy's serde form encoded with bincode
//! 2 (standard configuration: little-endian, variable-length integers, f64 as its 8 bytes, so
//! parameters round-trip bit for bit):
//!
//! | bytes  | content |
//! |--------|---------|
//! | 0..8   | the magic bytes `BPSPOLCY` |
//! | 8..10  | format version, u16 little-endian ([`FORMAT_VERSION`], 2) |
//! | 10..12 | policy kind, u16 little-endian ([`PolicyKind::code`]) |
//! | 12..20 | payload length in bytes, u64 little-endian |
//! | 20..24 | CRC-32 (IEEE) of bytes 0..20 followed by the payload, u32 little-endian |
//! | 24..   | payload |
//!
//! Reading checks each field in turn and reports the first that is wrong: not a checkpoint, a
//! version this build does not read, a truncated file, a checksum that does not match (any
//! changed byte of the header or the payload: [`Error::Payload`] saying "checksum"), another
//! kind of policy, or a payload that does not decode into a valid policy. Files of version 1
//! (a 20-byte header without the checksum, written before it existed) are still read; their
//! corruption can only be caught by the decoder. Files are read through [`load`], which refuses
//! files larger than [`MAX_FILE_BYTES`]. Swapping bincode for another encoder (postcard)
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
//! let mut corrupt = bytes.clone();
//! *corrupt.last_mut().unwrap() ^= 1;
//! let error = checkpoint::from_bytes::<SoftmaxTable>(&corrupt).unwrap_err();
//! assert!(error.to_string().contains("checksum"));
//! # Ok::<(), ope_policies::Error>(())
//! ```

use std::path::Path;

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::{Error, GaussianMlp, Result, SoftmaxTable};

/// The first eight bytes of every checkpoint.
pub const MAGIC: &[u8; 8] = b"BPSPOLCY";

/// The checkpoint format version this build writes. It also reads version 1, the same header
/// without the checksum.
pub const FORMAT_VERSION: u16 = 2;

/// The length of the header before the payload (version 2).
pub const HEADER_LEN: usize = 24;

/// The header length of version 1, which had no checksum.
const HEADER_LEN_V1: usize = 20;

/// The largest checkpoint file [`load`] reads: 64 MiB, some 8 million parameters. A larger
/// file (or an endless one such as `/dev/zero`) is refused after reading this much.
pub const MAX_FILE_BYTES: u64 = 64 * 1024 * 1024;

/// The policy classes a checkpoint can hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum PolicyKind {
    /// A [`SoftmaxTable`].
    SoftmaxTable,
    /// A [`GaussianMlp`].
    GaussianMlp,
    /// A [`crate::TimeDependentTable`].
    TimeDependentTable,
    /// A [`crate::CategoricalMlp`].
    CategoricalMlp,
}

impl PolicyKind {
    /// The code stored in a checkpoint header.
    pub fn code(self) -> u16 {
        match self {
            Self::SoftmaxTable => 1,
            Self::GaussianMlp => 2,
            Self::TimeDependentTable => 3,
            Self::CategoricalMlp => 4,
        }
    }

    /// The kind with a header code, if any.
    pub fn from_code(code: u16) -> Option<Self> {
        match code {
            1 => Some(Self::SoftmaxTable),
            2 => Some(Self::GaussianMlp),
            3 => Some(Self::TimeDependentTable),
            4 => Some(Self::CategoricalMlp),
            _ => None,
        }
    }

    /// The kind's name, as in the `kind` field of JSON files.
    pub fn name(self) -> &'static str {
        match self {
            Self::SoftmaxTable => crate::SOFTMAX_TABLE_KIND,
            Self::GaussianMlp => crate::GAUSSIAN_MLP_KIND,
            Self::TimeDependentTable => crate::TIME_DEPENDENT_TABLE_KIND,
            Self::CategoricalMlp => crate::CATEGORICAL_MLP_KIND,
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

impl Checkpoint for crate::TimeDependentTable {
    const KIND: PolicyKind = PolicyKind::TimeDependentTable;
}

impl Checkpoint for crate::CategoricalMlp {
    const KIND: PolicyKind = PolicyKind::CategoricalMlp;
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

/// How serde's own errors (`serde::de::Error`'s provided methods) begin.
const SERDE_STRUCTURAL_ERRORS: [&str; 7] = [
    "invalid type:",
    "invalid value:",
    "invalid length",
    "unknown variant",
    "unknown field",
    "missing field",
    "duplicate field",
];

fn decode<P: Checkpoint>(payload: &[u8]) -> Result<P> {
    let (policy, read) = bincode::serde::decode_from_slice(payload, bincode::config::standard())
        .map_err(|e| Error::Payload {
            reason: match e {
                // The policy's own validation message, passed through serde as is; serde's
                // structural messages ("invalid value: integer `32`, expected variant index
                // 0 <= i < 2") mean the bytes are not a policy at all.
                bincode::error::DecodeError::OtherString(message)
                    if !SERDE_STRUCTURAL_ERRORS
                        .iter()
                        .any(|p| message.starts_with(p)) =>
                {
                    message
                }
                bincode::error::DecodeError::UnexpectedEnd { .. } => {
                    "the payload ends before the policy does".to_owned()
                }
                other => format!(
                    "the payload does not decode as a {} policy ({other})",
                    P::KIND.name()
                ),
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
    let checksum = checksum(&bytes, &payload);
    bytes.extend_from_slice(&checksum.to_le_bytes());
    bytes.extend_from_slice(&payload);
    Ok(bytes)
}

/// CRC-32 of the header's first 20 bytes followed by the payload.
fn checksum(header: &[u8], payload: &[u8]) -> u32 {
    let mut hasher = crc32fast::Hasher::new();
    hasher.update(&header[..HEADER_LEN_V1]);
    hasher.update(payload);
    hasher.finalize()
}

/// The header fields of a checkpoint, after checking magic bytes, version, length and (from
/// version 2) checksum.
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
    let u16_at = |i: usize| {
        bytes
            .get(i..i + 2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
    };
    let Some(version) = u16_at(8) else {
        return Err(Error::Truncated {
            expected: HEADER_LEN,
            found: bytes.len(),
        });
    };
    let header_len = match version {
        1 => HEADER_LEN_V1,
        FORMAT_VERSION => HEADER_LEN,
        _ => {
            return Err(Error::UnsupportedVersion {
                found: version,
                supported: FORMAT_VERSION,
            });
        }
    };
    if bytes.len() < header_len {
        return Err(Error::Truncated {
            expected: header_len,
            found: bytes.len(),
        });
    }
    let kind = u16::from_le_bytes([bytes[10], bytes[11]]);
    let mut length = [0; 8];
    length.copy_from_slice(&bytes[12..20]);
    let payload_len = u64::from_le_bytes(length);
    let payload = &bytes[header_len..];
    if (payload.len() as u64) < payload_len {
        return Err(Error::Truncated {
            expected: usize::try_from(payload_len)
                .unwrap_or(usize::MAX)
                .saturating_add(header_len),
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
    if version == FORMAT_VERSION {
        let recorded = u32::from_le_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]);
        let computed = checksum(bytes, payload);
        if recorded != computed {
            return Err(Error::Payload {
                reason: format!(
                    "checksum mismatch (the header records CRC-32 {recorded:#010x}, the \
                     contents give {computed:#010x}): the file was changed or damaged after it \
                     was written; write it again from its source"
                ),
            });
        }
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

/// Reads a policy of type `P` from a checkpoint (version 2, or version 1 without a checksum).
///
/// # Errors
/// [`Error::NotACheckpoint`] without the magic bytes, [`Error::UnsupportedVersion`],
/// [`Error::Truncated`] if the bytes end before the header or the payload does,
/// [`Error::Payload`] for bytes after the payload, a checksum that does not match, or a
/// payload that does not decode into a valid policy (including one with a wrong shape or a
/// non-finite parameter), [`Error::WrongKind`] for another kind of policy.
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
/// [`Error::Io`] if the file cannot be read or is larger than [`MAX_FILE_BYTES`], and the
/// errors of [`from_bytes`].
pub fn load<P: Checkpoint>(path: impl AsRef<Path>) -> Result<P> {
    let path = path.as_ref();
    let bytes = read_bounded(path, MAX_FILE_BYTES).map_err(|source| Error::Io {
        action: "read",
        path: path.to_owned(),
        source,
    })?;
    from_bytes(&bytes)
}

/// The contents of the file at `path`, or an error of kind `InvalidData` if it holds more
/// than `limit` bytes (read no further than that, so `/dev/zero` ends too).
pub fn read_bounded(path: &Path, limit: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let mut bytes = Vec::new();
    std::fs::File::open(path)?
        .take(limit + 1)
        .read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than the limit of {limit} bytes for a policy file"),
        ));
    }
    Ok(bytes)
}
