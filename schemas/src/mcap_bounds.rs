//! What an MCAP reader may believe of a file before it allocates: a chunk's header
//! declares its decompressed size, and the decoder reserves that much. A 64 KB file
//! declaring a 2 GiB chunk drove `host recover` to 23.6 GB; a 2 KB one cost 753 MB.
//!
//! [`trusted_len`] walks the top-level records by their framing (opcode u8, length u64
//! LE; no decompression) and returns where the first chunk that declares more than
//! [`MAX_CHUNK_BYTES`], or more than [`MAX_CHUNK_RATIO`] times its compressed size (plus
//! 1 MiB), begins. Readers hand the library only the bytes before it, as if the file
//! were cut there, and report why.

/// The largest decompressed chunk a reader accepts, bytes (daq writes 1 MiB chunks;
/// other writers use up to tens of MiB).
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;
/// The largest decompressed/compressed ratio believed (zstd on sensor data: 2-20).
pub const MAX_CHUNK_RATIO: u64 = 1024;

const MAGIC_LEN: usize = 8;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0F;

/// The length of `buf`'s prefix a reader may hand to the MCAP library, and, when it is
/// shorter than `buf`, the reason.
pub fn trusted_len(buf: &[u8]) -> (usize, Option<String>) {
    let mut pos = MAGIC_LEN;
    while let Some(head) = buf.get(pos..pos.saturating_add(9)) {
        let op = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or_default());
        if op == OP_DATA_END {
            break; // the summary section holds no chunks
        }
        let body_start = pos + 9;
        let Some(end) = (body_start as u64)
            .checked_add(len)
            .filter(|e| *e <= buf.len() as u64)
        else {
            break; // cut off: the library reports that itself
        };
        if op == OP_CHUNK {
            if let Some(reason) = chunk_oversized(&buf[body_start..end as usize]) {
                return (pos, Some(format!("chunk at byte {pos}: {reason}")));
            }
        }
        pos = end as usize;
    }
    (buf.len(), None)
}

/// Why a chunk record's body must not be decompressed, if it must not.
fn chunk_oversized(body: &[u8]) -> Option<String> {
    let u64_at = |o: usize| {
        body.get(o..o + 8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap_or_default()))
    };
    // start time, end time, uncompressed size, uncompressed crc (u32), compression
    // (u32-prefixed string), records (u64-prefixed bytes).
    let uncompressed = u64_at(16)?;
    let clen = body
        .get(28..32)
        .map(|b| u32::from_le_bytes(b.try_into().unwrap_or_default()) as usize)?;
    let compressed = u64_at(32usize.checked_add(clen)?)?;
    let limit = MAX_CHUNK_BYTES.min(
        compressed
            .saturating_mul(MAX_CHUNK_RATIO)
            .saturating_add(1 << 20),
    );
    (uncompressed > limit).then(|| {
        format!(
            "declares {uncompressed} decompressed bytes from {compressed} compressed (at most \
             {limit} are believed); the file is read up to it"
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(uncompressed: u64, data: &[u8]) -> Vec<u8> {
        let mut body = Vec::new();
        body.extend(0u64.to_le_bytes());
        body.extend(1u64.to_le_bytes());
        body.extend(uncompressed.to_le_bytes());
        body.extend(0u32.to_le_bytes());
        body.extend(4u32.to_le_bytes());
        body.extend(b"zstd");
        body.extend((data.len() as u64).to_le_bytes());
        body.extend(data);
        let mut rec = vec![OP_CHUNK];
        rec.extend((body.len() as u64).to_le_bytes());
        rec.extend(body);
        rec
    }

    fn file(records: &[Vec<u8>]) -> Vec<u8> {
        let mut f = b"\x89MCAP0\r\n".to_vec();
        for r in records {
            f.extend(r);
        }
        f
    }

    #[test]
    fn honest_chunks_are_trusted_and_a_lying_one_ends_the_trusted_part() {
        let ok = chunk(3 << 20, &[0u8; 64 << 10]);
        let f = file(&[ok.clone(), ok.clone()]);
        assert_eq!(trusted_len(&f), (f.len(), None));
        // 2 GiB declared from 64 bytes: the trusted part ends where it begins.
        let liar = chunk(2 << 30, &[0u8; 64]);
        let f = file(&[ok.clone(), liar, ok.clone()]);
        let (n, why) = trusted_len(&f);
        assert_eq!(n, 8 + ok.len());
        assert!(why
            .unwrap()
            .contains("declares 2147483648 decompressed bytes"));
        // Over the absolute cap even with a plausible ratio.
        let big = chunk(MAX_CHUNK_BYTES + 1, &vec![0u8; 1 << 20]);
        assert_eq!(trusted_len(&file(&[big])).0, 8);
    }

    #[test]
    fn cut_and_garbage_input_never_panics() {
        let ok = chunk(1000, &[1u8; 100]);
        let f = file(&[ok]);
        for n in 0..f.len() {
            let _ = trusted_len(&f[..n]);
        }
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..2000 {
            let mut g = b"\x89MCAP0\r\n".to_vec();
            for _ in 0..(x % 200) {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                g.push(x as u8);
            }
            let (n, _) = trusted_len(&g);
            assert!(n <= g.len());
        }
    }
}
