//! `prep inspect`: the schema, label provenance and a summary of an output directory.

use std::fs::File;
use std::path::Path;

use parquet::file::reader::{FileReader, SerializedFileReader};

use crate::card::CARD_JSON;
use crate::error::PipelineError;
use deltavla_core::schema::{metadata, parse_label_columns};
use deltavla_core::ShardManifest;

pub fn inspect(dir: &Path) -> anyhow::Result<()> {
    let manifest = ShardManifest::load(dir)?;
    let first = manifest
        .shards
        .first()
        .ok_or_else(|| PipelineError::input(dir, None, "the manifest lists no shards"))?;
    let path = dir.join(&first.file);
    let file = File::open(&path).map_err(|e| PipelineError::io(&path, e))?;
    let reader = SerializedFileReader::new(file)
        .map_err(|e| PipelineError::input(&path, None, e.to_string()))?;
    let arrow_schema = parquet::arrow::parquet_to_arrow_schema(
        reader.metadata().file_metadata().schema_descr(),
        reader.metadata().file_metadata().key_value_metadata(),
    )
    .map_err(|e| PipelineError::input(&path, None, e.to_string()))?;
    deltavla_core::outln!("schema (shard schema v{}):", manifest.schema_version)?;
    for field in arrow_schema.fields() {
        deltavla_core::outln!("  {:<32} {}", field.name(), field.data_type())?;
    }
    if let Some(text) = arrow_schema.metadata().get(metadata::LABEL_COLUMNS) {
        let columns = parse_label_columns(text).map_err(|e| {
            PipelineError::input(
                &path,
                None,
                format!("unreadable {}: {e}", metadata::LABEL_COLUMNS),
            )
        })?;
        deltavla_core::outln!("label provenance:")?;
        for (name, column) in &columns {
            let p = &column.provenance;
            deltavla_core::outln!(
                "  {name}: {} (stage {} v{}, licence {})",
                p.producer,
                p.stage,
                p.stage_version,
                p.licence
            )?;
        }
    }
    let rows: usize = manifest.shards.iter().map(|s| s.rows).sum();
    let episodes: usize = manifest.shards.iter().map(|s| s.episodes.len()).sum();
    deltavla_core::outln!(
        "{} shards, {episodes} episodes, {rows} frames",
        manifest.shards.len()
    )?;
    if let Ok(text) = std::fs::read_to_string(dir.join(CARD_JSON)) {
        if let Ok(card) = serde_json::from_str::<serde_json::Value>(&text) {
            deltavla_core::outln!("statistics: {}", card["statistics"])?;
            if card["synthetic"] == serde_json::Value::Bool(true) {
                deltavla_core::outln!("note: SYNTHETIC data (embedded sample)")?;
            }
        }
    }
    Ok(())
}
