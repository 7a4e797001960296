//! MCAP records as prep reads them through the `mcap` crate, with the checks the crate leaves out (both
//! found by fuzzing, each aborting the process on a 14 PB allocation): a chunk is decompressed here, into
//! at most [`MAX_CHUNK_BYTES`] and exactly its declared size, CRC checked, and its records are then parsed
//! with the crate's length limit (its own chunk reader has none, so one record inside a chunk declaring a
//! huge length was allocated); and a chunk index entry must lie inside the file.

use std::borrow::Cow;
use std::sync::Arc;

use mcap::records::{ChunkHeader, ChunkIndex, Record};
use mcap::Channel;

/// The most a chunk may declare it holds once decompressed. Recorders write chunks of about 1 MiB (a few
/// MiB at most); a larger declaration is a corrupt header.
pub const MAX_CHUNK_BYTES: u64 = 1 << 30;

type Checked<T> = Result<T, String>;

fn corrupt(e: mcap::McapError) -> String {
    format!("corrupt MCAP data: {e}")
}

pub fn check_chunk_size(header: &ChunkHeader) -> Checked<()> {
    if header.uncompressed_size > MAX_CHUNK_BYTES {
        return Err(format!(
            "corrupt MCAP data: a chunk declares {} bytes uncompressed (more than {MAX_CHUNK_BYTES})",
            header.uncompressed_size
        ));
    }
    Ok(())
}

/// A chunk's records, decompressed (none, zstd or lz4) into exactly its declared size, its CRC checked.
pub fn decompress(header: &ChunkHeader, data: &[u8]) -> Checked<Vec<u8>> {
    check_chunk_size(header)?;
    let size =
        usize::try_from(header.uncompressed_size).map_err(|_| "a chunk too large".to_string())?;
    let content = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, size)
            .map_err(|e| format!("corrupt MCAP data: a zstd chunk does not decompress: {e}"))?,
        "lz4" => {
            use std::io::Read;
            let mut out = Vec::with_capacity(size);
            lz4::Decoder::new(data)
                .and_then(|d| d.take(size as u64 + 1).read_to_end(&mut out))
                .map_err(|e| format!("corrupt MCAP data: an lz4 chunk does not decompress: {e}"))?;
            out
        }
        other => {
            return Err(format!(
                "chunk compression '{other}' is not read (zstd, lz4 and none are)"
            ))
        }
    };
    if content.len() != size {
        return Err(format!(
            "corrupt MCAP data: a chunk declares {size} bytes uncompressed and holds {}",
            content.len()
        ));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&content) != header.uncompressed_crc {
        return Err("corrupt MCAP data: a chunk's CRC does not match".into());
    }
    Ok(content)
}

/// The byte range of the chunk record `index` points at, checked against a file of `size` bytes.
pub fn chunk_range(index: &ChunkIndex, size: u64) -> Checked<(u64, usize)> {
    let end = index.chunk_start_offset.saturating_add(index.chunk_length);
    if index.chunk_length <= 9 || end > size {
        return Err(format!(
            "the chunk index puts a chunk at bytes {}..{end} of a {size}-byte file (truncated or corrupt)",
            index.chunk_start_offset
        ));
    }
    let length =
        usize::try_from(index.chunk_length).map_err(|_| "a chunk too large to read".to_string())?;
    Ok((index.chunk_start_offset, length))
}

/// Every message of one chunk record (opcode, length, body: what [`chunk_range`] spans), with its
/// channel from `channel`.
pub fn chunk_messages(
    record: &[u8],
    channel: impl Fn(u16) -> Option<Arc<Channel<'static>>>,
    mut visit: impl FnMut(&Channel<'_>, u64, &[u8]),
) -> Checked<()> {
    let body = record
        .get(9..)
        .filter(|_| record.first() == Some(&mcap::records::op::CHUNK))
        .ok_or("the chunk index points where there is no chunk")?;
    let Ok(Record::Chunk { header, data }) = mcap::parse_record(mcap::records::op::CHUNK, body)
    else {
        return Err("the chunk index points where there is no chunk".into());
    };
    let content = decompress(&header, &data)?;
    for inner in mcap::read::LinearReader::sans_magic(&content) {
        if let Record::Message { header, data } = inner.map_err(corrupt)? {
            let channel = channel(header.channel_id).ok_or_else(|| {
                format!(
                    "a message on channel {} that the summary does not list",
                    header.channel_id
                )
            })?;
            visit(&channel, header.log_time, &data);
        }
    }
    Ok(())
}

/// Every message of a whole file read front to back (no chunk index to go by): top-level records, and
/// the records inside each chunk once its size is checked.
pub fn walk(bytes: &[u8], mut visit: impl FnMut(&Channel<'_>, u64, &[u8])) -> Checked<()> {
    let mut channels = mcap::read::ChannelAccumulator::default();
    let mut take =
        |record: Record<'_>, channels: &mut mcap::read::ChannelAccumulator<'_>| -> Checked<()> {
            match record {
                Record::Schema { header, data } => channels
                    .add_schema(header, Cow::Owned(data.into_owned()))
                    .map_err(corrupt),
                Record::Channel(channel) => channels.add_channel(channel).map_err(corrupt),
                Record::Message { header, data } => {
                    let channel = channels.get(header.channel_id).ok_or_else(|| {
                        format!(
                            "a message on channel {} before the channel is defined",
                            header.channel_id
                        )
                    })?;
                    visit(&channel, header.log_time, &data);
                    Ok(())
                }
                _ => Ok(()),
            }
        };
    for record in mcap::read::LinearReader::new(bytes).map_err(corrupt)? {
        match record.map_err(corrupt)? {
            Record::Chunk { header, data } => {
                let content = decompress(&header, &data)?;
                for inner in mcap::read::LinearReader::sans_magic(&content) {
                    take(inner.map_err(corrupt)?, &mut channels)?;
                }
            }
            other => take(other, &mut channels)?,
        }
    }
    Ok(())
}
