//! The fuzz targets' bodies: what each reader of user files does with arbitrary bytes. `fuzz/` runs them
//! under libFuzzer (`cargo +nightly fuzz run NAME`); `tests/fuzz_corpus.rs` replays their seed corpora and
//! every input a fuzzer once crashed on, on stable, in CI. A body must return for every input: errors are
//! fine, panics, hangs and unbounded allocations are the bugs.

use std::io::Cursor;

use crate::{foxglove, mcap_records, pixels, ros2_cdr, tf_example, tfrecord};

/// A target's body: it must return for every input.
pub type Target = fn(&[u8]);

/// Every target, by the name its corpus directory and fuzz binary have.
pub const TARGETS: &[(&str, Target)] = &[
    ("tfrecord", tfrecord_file),
    ("tf_example", tf_example_record),
    ("ros2_cdr", ros2_message),
    ("foxglove", foxglove_message),
    ("raw_pixels", raw_pixels),
    ("mcap", mcap_file),
    ("image_frame", image_frame),
    ("parquet", parquet_file),
    ("pytorch_checkpoint", pytorch_checkpoint),
    ("lerobot_meta", lerobot_meta),
];

/// A TFRecord file: its index, then every record read back and decoded as a `tf.train.Example`.
pub fn tfrecord_file(data: &[u8]) {
    let size = data.len() as u64;
    let mut input = Cursor::new(data);
    let Ok(offsets) = tfrecord::index(&mut input, size) else {
        return;
    };
    for offset in offsets {
        if let Ok(record) = tfrecord::read(&mut input, size, offset) {
            let _ = tf_example::decode(&record);
        }
    }
}

pub fn tf_example_record(data: &[u8]) {
    let _ = tf_example::decode(data);
}

/// One CDR message, decoded as every ROS 2 type the MCAP reader reads.
pub fn ros2_message(data: &[u8]) {
    let _ = ros2_cdr::image(data);
    let _ = ros2_cdr::compressed_image(data);
    let _ = ros2_cdr::joint_positions(data);
    let _ = ros2_cdr::string(data);
}

/// One protobuf message, decoded as every Foxglove type the MCAP reader reads.
pub fn foxglove_message(data: &[u8]) {
    let _ = foxglove::raw_image(data);
    let _ = foxglove::compressed_image(data);
    let _ = foxglove::joint_positions(data);
}

/// A raw image: the first bytes choose the layout (encoding, height, width, step), the rest are pixels.
pub fn raw_pixels(data: &[u8]) {
    let Some((head, pixels)) = data.split_first_chunk::<7>() else {
        return;
    };
    let encoding = ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "yuv422"][usize::from(head[0]) % 6];
    let height = usize::from(u16::from_le_bytes([head[1], head[2]]));
    let width = usize::from(u16::from_le_bytes([head[3], head[4]]));
    let step = usize::from(u16::from_le_bytes([head[5], head[6]]));
    let _ = pixels::raw_to_rgb(encoding, pixels, height, width, step);
}

/// An MCAP file as the reader takes it (`mcap_records`): its summary and every indexed chunk, then the
/// whole file front to back; every message decoded as each type the reader knows.
/// The mcap crate panics on some corrupt records; prep catches those (`deltavla_core::foreign`), so this
/// target does too.
pub fn mcap_file(data: &[u8]) {
    let _ = std::panic::catch_unwind(|| mcap_unguarded(data));
}

fn mcap_unguarded(data: &[u8]) {
    let decode = |_: &mcap::Channel<'_>, _: u64, message: &[u8]| {
        ros2_message(message);
        foxglove_message(message);
    };
    if let Ok(Some(summary)) = mcap::Summary::read(data) {
        for index in &summary.chunk_indexes {
            if let Ok((offset, length)) = mcap_records::chunk_range(index, data.len() as u64) {
                let record = &data[offset as usize..offset as usize + length];
                let _ = mcap_records::chunk_messages(
                    record,
                    |id| summary.channels.get(&id).cloned(),
                    decode,
                );
            }
        }
    }
    let _ = mcap_records::walk(data, decode);
}

/// A PNG or JPEG camera frame, decoded to RGB as the sources do.
pub fn image_frame(data: &[u8]) {
    if let Ok(image) = image::load_from_memory(data) {
        let _ = image.to_rgb8();
    }
}

/// A Parquet file (a LeRobot data or metadata file): every row group of every column read as Arrow.
/// The parquet crate panics on some corrupt files; prep catches those (`deltavla_core::foreign`), so
/// this target does too, and looks for everything else.
pub fn parquet_file(data: &[u8]) {
    let _ = std::panic::catch_unwind(|| parquet_unguarded(data));
}

fn parquet_unguarded(data: &[u8]) {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let Ok(builder) = ParquetRecordBatchReaderBuilder::try_new(bytes::Bytes::copy_from_slice(data))
    else {
        return;
    };
    if let Ok(reader) = builder.with_batch_size(64).build() {
        for batch in reader {
            if batch.is_err() {
                break;
            }
        }
    }
}

/// A LeRobot metadata file (`info.json`, or one line of `episodes.jsonl` / `tasks.jsonl`): parsed as JSON
/// the way prep reads it (`serde_json::Value`), then every string in it formatted as a path template, as
/// prep formats `data_path` and `video_path` (with `{video_key}` replaced first).
pub fn lerobot_meta(data: &[u8]) {
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(data) else {
        return;
    };
    let values = [
        ("episode_chunk", 3),
        ("episode_index", 1234),
        ("chunk_index", 3),
        ("file_index", 1234),
    ];
    let mut pending = vec![&value];
    while let Some(next) = pending.pop() {
        match next {
            serde_json::Value::String(text) => {
                let template = text.replace("{video_key}", "observation.images.main");
                let _ = crate::lerobot_meta::format_template(&template, &values);
            }
            serde_json::Value::Array(items) => pending.extend(items),
            serde_json::Value::Object(fields) => pending.extend(fields.values()),
            _ => {}
        }
    }
}

/// A PyTorch `.pth` checkpoint (zip + pickle, never executed): every tensor read.
pub fn pytorch_checkpoint(data: &[u8]) {
    thread_local! {
        static PATH: std::path::PathBuf = std::env::temp_dir().join(format!(
            "deltavla-fuzz-{}-{:?}.pth",
            std::process::id(),
            std::thread::current().id()
        ));
    }
    PATH.with(|path| {
        if std::fs::write(path, data).is_err() {
            return;
        }
        if let Ok(reader) = pytorch_reader::PytorchReader::new(path) {
            for (_, tensor) in reader.into_tensors() {
                let _ = tensor.read();
            }
        }
    });
}
