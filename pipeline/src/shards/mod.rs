//! Parquet shards: one row per frame, one row group per episode, zstd, schema and label provenance in the
//! file's key-value metadata, `created_by` pinned so bytes do not depend on the crate version. Column names
//! and metadata keys come from `deltavla_core::schema`, the definition the trainer reads with. Written
//! atomically; the shard manifest (`deltavla_core::manifest`) records each file's SHA-256.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::builder::{
    BinaryBuilder, FixedSizeListBuilder, Float16Builder, Float32Builder, UInt32Builder,
    UInt8Builder,
};
use arrow_array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;

use deltavla_core::f16::f16s_from_le_bytes;
use deltavla_core::hashing::KeyHasher;
use deltavla_core::schema::{column, metadata, LabelColumn, LabelColumns, CREATED_BY};
use deltavla_core::{Provenance, SCHEMA_VERSION};

use crate::dag::{ColumnSpec, Element, StageOutput};
use crate::episode::Episode;
use crate::error::{PipelineError, Result};

/// Everything needed to write one shard.
pub struct ShardInput<'a> {
    pub episodes: Vec<(&'a Episode, Vec<&'a StageOutput>)>,
}

/// The static description of the shard layout for one run.
pub struct ShardLayout {
    pub cameras: Vec<String>,
    pub state_dim: usize,
    pub action_dim: usize,
    pub label_columns: Vec<(ColumnSpec, Provenance)>,
    pub orientation: String,
    pub engine: String,
}

fn png(frame: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(
        frame,
        width as u32,
        height as u32,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| PipelineError::Other(format!("PNG encoding failed: {e}")))?;
    Ok(out)
}

fn element_type(element: Element) -> DataType {
    match element {
        Element::F32 => DataType::Float32,
        Element::F16 => DataType::Float16,
        Element::U8 => DataType::UInt8,
        Element::U32 => DataType::UInt32,
    }
}

fn list_of(element: DataType, len: usize) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", element, false)), len as i32)
}

impl ShardLayout {
    /// The label columns' record stored under `deltavla.label_columns` (and shown in the data card).
    pub fn label_columns(&self) -> LabelColumns {
        self.label_columns
            .iter()
            .map(|(spec, provenance)| {
                (
                    spec.name.to_string(),
                    LabelColumn {
                        element: spec.element,
                        meaning: spec.meaning.to_string(),
                        provenance: provenance.clone(),
                        shape_per_frame: spec.shape.clone(),
                    },
                )
            })
            .collect()
    }

    pub fn schema(&self) -> Result<Schema> {
        let mut fields = vec![
            Field::new(column::EPISODE_INDEX, DataType::UInt32, false),
            Field::new(column::FRAME_INDEX, DataType::UInt32, false),
            Field::new(column::TIMESTAMP, DataType::Float32, false),
            Field::new(column::TASK_INDEX, DataType::UInt32, false),
            Field::new(column::INSTRUCTION, DataType::Utf8, false),
            Field::new(column::EPISODE_KEY, DataType::Utf8, false),
        ];
        for camera in &self.cameras {
            fields.push(Field::new(column::image(camera), DataType::Binary, false));
        }
        fields.push(Field::new(
            column::STATE,
            list_of(DataType::Float32, self.state_dim),
            false,
        ));
        fields.push(Field::new(
            column::ACTION,
            list_of(DataType::Float32, self.action_dim),
            false,
        ));
        for (spec, _) in &self.label_columns {
            let n = spec.values_per_frame();
            let data_type = if spec.shape.is_empty() {
                element_type(spec.element)
            } else {
                list_of(element_type(spec.element), n)
            };
            fields.push(Field::new(spec.name, data_type, false));
        }
        let label_columns = deltavla_core::schema::label_columns_json(&self.label_columns())
            .map_err(|e| PipelineError::Other(format!("label column metadata: {e}")))?;
        let metadata: std::collections::HashMap<String, String> = [
            (metadata::SCHEMA_VERSION, SCHEMA_VERSION.to_string()),
            (metadata::ORIENTATION, self.orientation.clone()),
            (metadata::ENGINE, self.engine.clone()),
            (metadata::LABEL_COLUMNS, label_columns),
        ]
        .into_iter()
        .map(|(key, value)| (key.to_string(), value))
        .collect();
        Ok(Schema::new(fields).with_metadata(metadata))
    }

    /// Writes the shard to bytes and returns them with the SHA-256 of every column's content.
    pub fn write(
        &self,
        input: &ShardInput<'_>,
    ) -> Result<(Vec<u8>, BTreeMap<String, String>, usize)> {
        let schema = Arc::new(self.schema()?);
        let properties = WriterProperties::builder()
            .set_compression(Compression::ZSTD(
                ZstdLevel::try_new(3).map_err(|e| PipelineError::Other(e.to_string()))?,
            ))
            .set_created_by(CREATED_BY.to_string())
            .build();
        let mut bytes = Vec::new();
        let mut writer = ArrowWriter::try_new(&mut bytes, schema.clone(), Some(properties))
            .map_err(|e| PipelineError::Other(format!("parquet writer: {e}")))?;
        let mut hashers: BTreeMap<String, KeyHasher> = BTreeMap::new();
        let mut rows = 0;
        for (episode, outputs) in &input.episodes {
            let batch = self.episode_batch(schema.clone(), episode, outputs)?;
            for (field, column) in schema.fields().iter().zip(batch.columns()) {
                let data = column.to_data();
                let hasher = hashers
                    .entry(field.name().clone())
                    .or_insert_with(|| KeyHasher::new("deltavla.column.v1"));
                for buffer in data.buffers() {
                    hasher.field(buffer.as_slice());
                }
                for child in data.child_data() {
                    for buffer in child.buffers() {
                        hasher.field(buffer.as_slice());
                    }
                }
            }
            rows += batch.num_rows();
            writer
                .write(&batch)
                .map_err(|e| PipelineError::Other(format!("parquet write: {e}")))?;
            // One row group per episode, so readers can fetch an episode without decoding others.
            writer
                .flush()
                .map_err(|e| PipelineError::Other(format!("parquet write: {e}")))?;
        }
        writer
            .close()
            .map_err(|e| PipelineError::Other(format!("parquet close: {e}")))?;
        let hashes = hashers.into_iter().map(|(k, v)| (k, v.finish())).collect();
        Ok((bytes, hashes, rows))
    }

    fn episode_batch(
        &self,
        schema: Arc<Schema>,
        episode: &Episode,
        outputs: &[&StageOutput],
    ) -> Result<RecordBatch> {
        let t = episode.frames;
        let fail =
            |reason: String| PipelineError::input(&episode.source_path, Some(&episode.key), reason);
        let mut columns: Vec<ArrayRef> = vec![
            Arc::new(UInt32Array::from(vec![episode.index; t])),
            Arc::new(UInt32Array::from_iter_values(0..t as u32)),
            Arc::new(Float32Array::from_iter_values(
                (0..t).map(|i| i as f32 / episode.fps),
            )),
            Arc::new(UInt32Array::from(vec![episode.task_index; t])),
            Arc::new(StringArray::from(vec![episode.instruction.as_str(); t])),
            Arc::new(StringArray::from(vec![episode.key.as_str(); t])),
        ];
        for name in &self.cameras {
            let camera = episode.camera(name).ok_or_else(|| {
                fail(format!(
                    "has no '{name}' camera, which other episodes of this dataset have"
                ))
            })?;
            let mut builder = BinaryBuilder::new();
            for i in 0..t {
                builder.append_value(png(camera.frame(i), camera.width, camera.height)?);
            }
            columns.push(Arc::new(builder.finish()));
        }
        for (values, dim, what) in [
            (&episode.state, self.state_dim, "state"),
            (&episode.actions, self.action_dim, "action"),
        ] {
            if values.len() != t * dim {
                return Err(fail(format!(
                    "{what} has dimension {} but the dataset's is {dim}",
                    values.len() / t
                )));
            }
            let mut builder = FixedSizeListBuilder::new(Float32Builder::new(), dim as i32)
                .with_field(Arc::new(Field::new("item", DataType::Float32, false)));
            for row in values.chunks_exact(dim) {
                builder.values().append_slice(row);
                builder.append(true);
            }
            columns.push(Arc::new(builder.finish()));
        }
        for (spec, _) in &self.label_columns {
            let (_, element, _, bytes) = outputs
                .iter()
                .find_map(|o| o.column(spec.name))
                .ok_or_else(|| {
                    PipelineError::Other(format!("stage output lacks column {}", spec.name))
                })?;
            let n = spec.values_per_frame();
            if *element != spec.element || bytes.len() != t * n * element.size() {
                return Err(PipelineError::Other(format!(
                    "column {} has the wrong size",
                    spec.name
                )));
            }
            columns.push(column_array(spec, bytes, n));
        }
        RecordBatch::try_new(schema, columns)
            .map_err(|e| PipelineError::Other(format!("shard batch: {e}")))
    }
}

fn column_array(spec: &ColumnSpec, bytes: &[u8], n: usize) -> ArrayRef {
    let field = |dt: DataType| Arc::new(Field::new("item", dt, false));
    match (spec.element, spec.shape.is_empty()) {
        (Element::U32, true) => Arc::new(UInt32Array::from_iter_values(
            bytes
                .chunks_exact(4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        )),
        (Element::U8, true) => Arc::new(arrow_array::UInt8Array::from(bytes.to_vec())),
        (Element::F16, true) => Arc::new(arrow_array::Float16Array::from_iter_values(
            f16s_from_le_bytes(bytes),
        )),
        (Element::F16, false) => {
            let mut builder = FixedSizeListBuilder::new(Float16Builder::new(), n as i32)
                .with_field(field(DataType::Float16));
            for row in bytes.chunks_exact(2 * n) {
                builder
                    .values()
                    .append_slice(&f16s_from_le_bytes(row).collect::<Vec<_>>());
                builder.append(true);
            }
            Arc::new(builder.finish())
        }
        (Element::F32, true) => Arc::new(Float32Array::from_iter_values(
            bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        )),
        (Element::F32, false) => {
            let mut builder = FixedSizeListBuilder::new(Float32Builder::new(), n as i32)
                .with_field(field(DataType::Float32));
            for row in bytes.chunks_exact(4 * n) {
                builder.values().append_slice(
                    &row.chunks_exact(4)
                        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                        .collect::<Vec<_>>(),
                );
                builder.append(true);
            }
            Arc::new(builder.finish())
        }
        (Element::U8, false) => {
            let mut builder = FixedSizeListBuilder::new(UInt8Builder::new(), n as i32)
                .with_field(field(DataType::UInt8));
            for row in bytes.chunks_exact(n) {
                builder.values().append_slice(row);
                builder.append(true);
            }
            Arc::new(builder.finish())
        }
        (Element::U32, false) => {
            let mut builder = FixedSizeListBuilder::new(UInt32Builder::new(), n as i32)
                .with_field(field(DataType::UInt32));
            for row in bytes.chunks_exact(4 * n) {
                builder.values().append_slice(
                    &row.chunks_exact(4)
                        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                        .collect::<Vec<_>>(),
                );
                builder.append(true);
            }
            Arc::new(builder.finish())
        }
    }
}
