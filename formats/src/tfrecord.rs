//! TFRecord framing: each record is `length: u64 LE`, `masked_crc32c(length): u32 LE`, `data`,
//! `masked_crc32c(data): u32 LE`. Read from anything seekable (a file, or bytes in memory when fuzzed);
//! both checksums are verified, and a length is checked against the input's size before anything is
//! allocated for it.

use std::io::{Read, Seek, SeekFrom};

/// CRC-32C (Castagnoli), bit-reflected, as TFRecord uses it.
pub fn crc32c(bytes: &[u8]) -> u32 {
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
pub fn masked_crc(bytes: &[u8]) -> u32 {
    crc32c(bytes).rotate_right(15).wrapping_add(0xA282_EAD8)
}

/// What is wrong with a record.
#[derive(Debug)]
pub enum RecordError {
    /// The input ends inside the record.
    Truncated,
    /// The length field's checksum does not match.
    LengthCrc,
    /// The data's checksum does not match.
    DataCrc,
    Io(std::io::Error),
}

impl std::fmt::Display for RecordError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RecordError::Truncated => f.write_str("the file ends inside the record (truncated)"),
            RecordError::LengthCrc => {
                f.write_str("the length's CRC does not match (corrupt framing)")
            }
            RecordError::DataCrc => f.write_str("the data's CRC does not match (corrupt record)"),
            RecordError::Io(e) => write!(f, "{e}"),
        }
    }
}

fn read_exact(input: &mut impl Read, buf: &mut [u8]) -> Result<(), RecordError> {
    input.read_exact(buf).map_err(|e| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            RecordError::Truncated
        } else {
            RecordError::Io(e)
        }
    })
}

/// A record header: its data length, checked against its checksum.
fn header(input: &mut impl Read) -> Result<u64, RecordError> {
    let mut header = [0u8; 12];
    read_exact(input, &mut header)?;
    let (length, stored) = header.split_at(8);
    let stored = u32::from_le_bytes([stored[0], stored[1], stored[2], stored[3]]);
    if stored != masked_crc(length) {
        return Err(RecordError::LengthCrc);
    }
    let mut bytes = [0u8; 8];
    bytes.copy_from_slice(length);
    Ok(u64::from_le_bytes(bytes))
}

/// Where each record starts (byte offset of its header) in an input of `size` bytes, in order. Only the
/// framing is walked: a record whose length is unreadable or runs past the end is listed last and the
/// walk stops, so reading it reports the defect for that record alone.
pub fn index<R: Read + Seek>(input: &mut R, size: u64) -> std::io::Result<Vec<u64>> {
    let mut records = Vec::new();
    let mut at = 0u64;
    input.seek(SeekFrom::Start(0))?;
    while at < size {
        records.push(at);
        let Ok(length) = header(input) else { break };
        match at
            .checked_add(16)
            .and_then(|e| e.checked_add(length))
            .filter(|&e| e <= size)
        {
            Some(end) => {
                input.seek(SeekFrom::Start(end))?;
                at = end;
            }
            None => break,
        }
    }
    Ok(records)
}

/// The data of the record whose header is at `offset` in an input of `size` bytes, both checksums
/// verified.
pub fn read<R: Read + Seek>(input: &mut R, size: u64, offset: u64) -> Result<Vec<u8>, RecordError> {
    input
        .seek(SeekFrom::Start(offset))
        .map_err(RecordError::Io)?;
    let length = header(input)?;
    // The record must fit in what is left of the input: a corrupt length is never allocated.
    let fits = offset
        .checked_add(16)
        .and_then(|e| e.checked_add(length))
        .is_some_and(|end| end <= size);
    let length = usize::try_from(length)
        .ok()
        .filter(|_| fits)
        .ok_or(RecordError::Truncated)?;
    let mut data = vec![0u8; length];
    read_exact(input, &mut data)?;
    let mut crc = [0u8; 4];
    read_exact(input, &mut crc)?;
    if u32::from_le_bytes(crc) != masked_crc(&data) {
        return Err(RecordError::DataCrc);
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

    #[test]
    fn a_huge_length_with_a_valid_checksum_is_truncation_not_an_allocation() {
        let length = u64::MAX / 2;
        let mut record = length.to_le_bytes().to_vec();
        record.extend(masked_crc(&record).to_le_bytes());
        record.extend([0u8; 8]);
        let size = record.len() as u64;
        let mut input = std::io::Cursor::new(record);
        assert_eq!(index(&mut input, size).unwrap(), vec![0]);
        assert!(matches!(
            read(&mut input, size, 0),
            Err(RecordError::Truncated)
        ));
    }
}
