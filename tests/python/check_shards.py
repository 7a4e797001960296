"""Opens every shard of a `prep run` output with pyarrow and checks the documented schema (docs/shard-schema.md).

usage: python3 check_shards.py OUT_DIR
"""
import json
import sys

import pyarrow as pa
import pyarrow.parquet as pq

EXPECTED = {
    "episode_index": pa.uint32(), "frame_index": pa.uint32(), "timestamp": pa.float32(),
    "task_index": pa.uint32(), "instruction": pa.string(), "episode_key": pa.string(),
    "observation.images.agentview": pa.binary(),
    "motion.target_frame_index": pa.uint32(),
}
LISTS = {"observation.state": pa.float32(), "action": pa.float32(), "motion.displacement": pa.float32(),
         "motion.visible": pa.uint8(), "motion.mask": pa.uint8()}


def main(out):
    manifest = json.load(open(f"{out}/shards.json"))
    assert manifest["schema_version"] == 1, manifest["schema_version"]
    total = 0
    for shard in manifest["shards"]:
        path = f"{out}/{shard['file']}"
        parquet = pq.ParquetFile(path)
        schema = parquet.schema_arrow
        for name, kind in EXPECTED.items():
            assert schema.field(name).type == kind, (name, schema.field(name).type)
        for name, kind in LISTS.items():
            field = schema.field(name).type
            assert pa.types.is_fixed_size_list(field) and field.value_type == kind, (name, field)
        metadata = {k.decode(): v.decode() for k, v in schema.metadata.items()}
        assert metadata["deltavla.schema_version"] == "1"
        columns = json.loads(metadata["deltavla.label_columns"])
        assert columns["motion.mask"]["provenance"]["licence"], columns
        assert parquet.metadata.num_row_groups == len(shard["episodes"]), "one row group per episode"
        assert parquet.metadata.row_group(0).column(0).compression == "ZSTD"
        table = parquet.read()
        assert table.num_rows == shard["rows"]
        png = table.column("observation.images.agentview")[0].as_py()
        assert png.startswith(b"\x89PNG"), "frames are PNG"
        assert len(table.column("motion.mask")[0].as_py()) == 196
        total += table.num_rows
    print(f"ok: {len(manifest['shards'])} shards, {total} rows")


if __name__ == "__main__":
    main(sys.argv[1])
