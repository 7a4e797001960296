//! TFRecord files (the container of RLDS / TFDS datasets), read without TensorFlow. Each record is
//! `u64 length (LE) · u32 masked CRC32C of the length · data · u32 masked CRC32C of the data`; both checksums
//! are verified, so a flipped bit or a cut file is an error naming the file and the record, never a
//! silently different episode.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use crate::error::{PipelineError, Result};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), the checksum TFRecord uses.
fn crc32c(bytes: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut table = [0u32; 256];
        for (i, entry) in table.iter_mut().enumerate() {
            let mut crc = i as u32;
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0x82F6_3B78
                } else {
                    crc >> 1
                };
            }
            *entry = crc;
        }
        table
    });
    let mut crc = !0u32;
    for &byte in bytes {
        crc = table[((crc ^ u32::from(byte)) & 0xFF) as usize] ^ (crc >> 8);
    }
    !crc
}

/// TFRecord's masking of a CRC (rotate right by 15, add a constant), so that CRCs of CRCs stay useful.
fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c(bytes);
    (crc.rotate_right(15)).wrapping_add(0xA282_EAD8)
}

fn bad(path: &Path, reason: impl Into<String>) -> PipelineError {
    PipelineError::input(path, None, reason)
}

fn read_exact_or(file: &mut File, buf: &mut [u8], path: &Path, what: &str) -> Result<()> {
    file.read_exact(buf).map_err(|e| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            bad(
                path,
                format!("{what}: the file ends inside the record (truncated)"),
            )
        } else {
            PipelineError::io(path, e)
        }
    })
}

/// Where each record starts (byte offset of its header), in file order. Only the framing is walked: a
/// record whose length is unreadable or runs past the end of the file is listed last and the walk stops,
/// so reading it reports the defect for that record (and `--on-error skip` can quarantine it).
pub fn index(path: &Path) -> Result<Vec<u64>> {
    let mut file = File::open(path).map_err(|e| PipelineError::io(path, e))?;
    let size = file
        .metadata()
        .map_err(|e| PipelineError::io(path, e))?
        .len();
    let mut records = Vec::new();
    let mut at = 0u64;
    while at < size {
        records.push(at);
        let mut header = [0u8; 12];
        if file.read_exact(&mut header).is_err() {
            break;
        }
        let length = u64::from_le_bytes(header[..8].try_into().unwrap_or_default());
        let stored = u32::from_le_bytes(header[8..].try_into().unwrap_or_default());
        let end = at
            .checked_add(16)
            .and_then(|e| e.checked_add(length))
            .filter(|&e| e <= size);
        match end {
            Some(end) if stored == masked_crc(&header[..8]) => {
                file.seek(SeekFrom::Start(end))
                    .map_err(|e| PipelineError::io(path, e))?;
                at = end;
            }
            _ => break,
        }
    }
    Ok(records)
}

/// The data of the record whose header is at `offset` (from `index`), both checksums verified.
pub fn read(path: &Path, offset: u64, record: usize) -> Result<Vec<u8>> {
    let mut file = File::open(path).map_err(|e| PipelineError::io(path, e))?;
    file.seek(SeekFrom::Start(offset))
        .map_err(|e| PipelineError::io(path, e))?;
    let what = format!("record {record} (byte {offset})");
    let mut header = [0u8; 12];
    read_exact_or(&mut file, &mut header, path, &what)?;
    if u32::from_le_bytes(header[8..].try_into().unwrap_or_default()) != masked_crc(&header[..8]) {
        return Err(bad(
            path,
            format!("{what}: the length's CRC does not match (corrupt framing)"),
        ));
    }
    let length = u64::from_le_bytes(header[..8].try_into().unwrap_or_default());
    let length = usize::try_from(length).map_err(|_| bad(path, format!("{what} is too large")))?;
    let mut data = vec![0u8; length];
    read_exact_or(&mut file, &mut data, path, &what)?;
    let mut crc = [0u8; 4];
    read_exact_or(&mut file, &mut crc, path, &what)?;
    if u32::from_le_bytes(crc) != masked_crc(&data) {
        return Err(bad(
            path,
            format!("{what}: the data's CRC does not match (corrupt record)"),
        ));
    }
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // The CRC-32C check value of "123456789" (RFC 3720, appendix B.4).
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
    }
}
