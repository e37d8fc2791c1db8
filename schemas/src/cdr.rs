//! CDR (XCDR1, "plain" CDR) payloads as MCAP's `ros2` profile and rosbag2 store them:
//! a 4-byte RTPS encapsulation header, then the CDR body.
//!
//! The header is 2 bytes of representation id, big-endian (`CDR_BE` = `00 00`,
//! `CDR_LE` = `00 01`), and 2 option bytes (`00 00`). Alignment in the body is relative to
//! the first byte after the header: `cdr_encoding`'s serializer counts bytes from 0 for
//! each call, so the body is serialized by its own call after the header is written.
//!
//! Built on `cdr-encoding` (RustDDS's serde CDR crate).

use byteorder::{BigEndian, LittleEndian};
use serde::{Deserialize, Serialize};

/// Representation id of plain CDR, big-endian.
pub const CDR_BE: [u8; 2] = [0x00, 0x00];
/// Representation id of plain CDR, little-endian (what ROS 2 on x86/ARM writes).
pub const CDR_LE: [u8; 2] = [0x00, 0x01];
/// Encapsulation header written by [`encode`]: `CDR_LE`, options 0.
pub const HEADER_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Why a CDR payload could not be encoded or decoded.
#[derive(Debug, thiserror::Error)]
pub enum CdrError {
    #[error("CDR payload too short: {len} bytes, the encapsulation header alone needs 4")]
    TooShort { len: usize },
    #[error(
        "unsupported CDR representation id {id:#06x}: only CDR_BE (0x0000) and CDR_LE \
         (0x0001) are handled (not PL_CDR or XCDR2)"
    )]
    UnknownRepresentation { id: u16 },
    #[error("CDR body: {0}")]
    Body(#[from] cdr_encoding::Error),
}

/// Encodes `value` as a little-endian CDR payload into `out`, replacing its contents.
///
/// `out` keeps its capacity: once it has grown to the largest message it has held,
/// encoding allocates nothing (`cdr_encoding::to_writer` writes straight into the
/// `&mut Vec<u8>` through `io::Write`; it does not build its own buffer).
///
/// Fails only if a `Serialize` impl reports an error or a sequence has no known length;
/// none of this crate's messages do.
pub fn encode<T: Serialize>(value: &T, out: &mut Vec<u8>) -> Result<(), CdrError> {
    out.clear();
    encode_append(value, out)
}

/// Like [`encode`] but appends to `out` (the payload starts at `out.len()`).
pub fn encode_append<T: Serialize>(value: &T, out: &mut Vec<u8>) -> Result<(), CdrError> {
    out.extend_from_slice(&HEADER_LE);
    // A fresh serializer counts from 0, so alignment is relative to the body start.
    cdr_encoding::to_writer::<T, LittleEndian, _>(&mut *out, value)?;
    Ok(())
}

/// Encodes into a new `Vec` (for tests and cold paths).
pub fn to_vec<T: Serialize>(value: &T) -> Result<Vec<u8>, CdrError> {
    let mut out = Vec::new();
    encode(value, &mut out)?;
    Ok(out)
}

/// Decodes a CDR payload (little- or big-endian plain CDR) into `T`.
///
/// Bytes after the message are ignored: RTPS may pad a payload to a multiple of 4 and
/// says so only in the option bytes.
pub fn decode<'de, T: Deserialize<'de>>(payload: &'de [u8]) -> Result<T, CdrError> {
    if payload.len() < 4 {
        return Err(CdrError::TooShort { len: payload.len() });
    }
    let (header, body) = payload.split_at(4);
    let value = match [header[0], header[1]] {
        CDR_LE => cdr_encoding::from_bytes::<T, LittleEndian>(body)?.0,
        CDR_BE => cdr_encoding::from_bytes::<T, BigEndian>(body)?.0,
        id => {
            return Err(CdrError::UnknownRepresentation {
                id: u16::from_be_bytes(id),
            })
        }
    };
    Ok(value)
}
