"""Scene storage and loading: versioned schema, shard files, grain pipeline.

- schema: `FIELDS`, `SCHEMA_VERSION`, `validate_record` and the `DataError` family.
- shards: `write_shard`, `ShardReader` (indexed records with per-field CRC32).
- loader: `SceneSource`, `make_dataset`, `make_iterator`, `pad_scene`, `PadConfig`,
  `dataset_padding` (a data set's own padding), `batch_spec`, `to_pdm_scene`, `read_manifest`
  (a data set's manifest, checked), `SceneInputs` (which shard groups to
  read: VLM states, cameras), `decode_view` / `decode_cameras` (the release's camera
  preprocessing).
- navsim: `python -m cfjax.data.navsim pack` (NAVSIM staging -> a data set with the `navsim`
  field group).
"""

from cfjax.data.loader import (
    PadConfig,
    SceneInputs,
    SceneSource,
    batch_spec,
    dataset_padding,
    decode_cameras,
    decode_view,
    make_dataset,
    make_iterator,
    pad_scene,
    read_manifest,
    shard_paths,
    to_pdm_scene,
)
from cfjax.data.schema import (
    FIELDS,
    SCHEMA_VERSION,
    CorruptShardError,
    DataError,
    FieldShapeError,
    IncompleteDatasetError,
    MismatchedShardError,
    MissingFieldError,
    NonFiniteError,
    SchemaVersionError,
    validate_record,
)
from cfjax.data.shards import ShardReader, write_shard

__all__ = [
    "PadConfig",
    "dataset_padding",
    "decode_cameras",
    "decode_view",
    "SceneInputs",
    "SceneSource",
    "batch_spec",
    "make_dataset",
    "make_iterator",
    "pad_scene",
    "read_manifest",
    "shard_paths",
    "to_pdm_scene",
    "FIELDS",
    "SCHEMA_VERSION",
    "CorruptShardError",
    "DataError",
    "FieldShapeError",
    "IncompleteDatasetError",
    "MismatchedShardError",
    "MissingFieldError",
    "NonFiniteError",
    "SchemaVersionError",
    "validate_record",
    "ShardReader",
    "write_shard",
]
