"""Sharded, checksummed, resumable datasets: the one format every producer writes and the
trainer reads (DESIGN.md, "Shards").

Layout of a dataset folder::

    <dataset>/
      manifest.json              written LAST; its presence means "complete"
      README.md                  the data card (drivecore.cards)
      train-00000.parquet ...    sample shards ``{split}-{index:05d}.parquet``, bounded by rows
      val-00000.parquet          and bytes; rows sorted by (split, log_id, sample_id)
      images/images-00000.parquet  the content-addressed image store, one file per log (log-id
                                 order): image_id (XXH3-128 hex of the encoded bytes), camera, log_id,
                                 t_ns, width, height, format, data; every image stored once
      .parts/                    only while writing (per-log parts, merge plan); removed at the end

Every sample row has the reserved columns ``sample_id`` (str, unique in the dataset),
``log_id``, ``split``, ``image_ids`` (list[str]: image ids in the dataset's fixed camera order,
e.g. ``drivecore.schema.NUPLAN_CAMERAS``; a subset of the cameras is fine) and ``cameras``
(list[str], the camera of each id; filled by the writer), plus the producer's declared columns:
plain pyarrow columns, JSON columns (any JSON-able value) and tensor columns (fixed-shape numpy
arrays, bit-exact). Shards read with plain pyarrow, DuckDB (``SELECT * FROM 'dir/*.parquet'``)
and Hugging Face ``datasets`` (the card's ``configs`` name the files of each split).

Writing (a producer: logs in any order, from any number of processes)::

    from drivecore.shards import DatasetWriter, TensorSpec
    w = DatasetWriter(out_dir, name="drivevqa", version="0.1.0", config=cfg,
                      schema=pa.schema([("task", pa.string()), ("category", pa.string()),
                                        ("question", pa.string()), ("answer", pa.string())]),
                      json_columns=["meta"],                                   # optional
                      tensor_columns={"feat": TensorSpec((4, 8), "float32")},  # optional
                      splits={"train": 0.8, "val": 0.1, "test": 0.1},
                      sources=[store_dir], component="drivevqa",
                      card={"license": "CC-BY-NC-SA-4.0",
                            "sources": [{"name": "nuPlan", "license": "CC-BY-NC-SA-4.0"}]})
    for log_id in log_ids:
        if w.has_log(log_id):                   # resumed run: this log is already written
            continue
        with w.log(log_id) as lw:               # split = assign_split(log_id, ratios, salt)
            ids = lw.add_views(log_reader, t_ns)   # nearest image per camera from a SceneStore log
            # or: ids = [lw.add_image(jpeg_bytes, camera=cam, t_ns=t) for cam, t, jpeg_bytes in views]
            lw.add({"sample_id": sid, "image_ids": ids, "task": "...", "category": "...",
                    "question": "...", "answer": "...", "meta": {...},
                    "feat": np.zeros((4, 8), np.float32)})
        # leaving the block commits the log atomically; an exception discards it
    manifest = w.finalize(card={"statistics": {"text-only prior accuracy": 0.41}})

* ``w.add_log(log_id, rows, images)`` is the one-call form (images: ``ImageRecord`` with bytes
  or ``(camera, t_ns, bytes)``; ids from :func:`image_id`). Add a log's images before its rows.
* Byte-identical output whatever the order of logs or rows, the number of worker processes
  (each makes its own ``DatasetWriter`` on the same folder; exactly one calls ``finalize``
  after all are done) and after any crash (``kill -9``) and rerun.
* Splits are per log, never per sample (``split=`` on ``w.log`` overrides the hash split).
* Memory: one log's rows and images while writing it; one shard plus one log part at merge.
* Rows without images (text only, planner feature caches) simply leave ``image_ids`` out.
* From a scene store, ``lw.add_store_images(log_reader, [(camera, t_ns), ...], sizes)`` adds many
  images with one gathered read and takes their ids from the store's checked image index (no
  second hash of the bytes). ``lw.stored_elsewhere(ids)`` names images an earlier log (log-id
  order) stores too: the log's part leaves them out, so every part becomes its image shard by
  a hard link and the merge copies no image bytes.
* A scene-store source is fingerprinted from its logs' manifests (they hash every file), not by
  reading its images again.
* A commit writes the log's parts, then seals it (image part fsynced and renamed, marker written
  last). ``with w.deferred_commits():`` seals on a background thread while the producer writes
  the next log; ``with w.handed_over_commits() as pending:`` leaves the seals (plain dicts) to
  another writer of the folder (``w.seal_log(p)`` / ``w.seal_later(p)``: a pool worker's parent).
  A log exists (``has_log``) only once sealed; the bytes are the same either way.

Reading (the trainer; map-style, DataLoader/DDP-safe, files opened lazily per process)::

    ds = open_dataset(path, split="train")   # verify=True: sizes + sha256 of the split's shards;
                                             # "full" (+ image shards), "size", False
    len(ds); row = ds[i]                     # dict; tensors as numpy, JSON columns decoded
    imgs = ds.row_images(row, size=(448, 252))   # uint8 RGB (H, W, 3), in camera order
    ds.row_cameras(row); ds.decode_image(image_id); ds.image_bytes(image_id)
    ds.images.meta(image_id)                 # ImageMeta(camera, log_id, t_ns, width, height, ...)
    order = ds.order(seed, epoch)            # permutation, a pure function of (seed, epoch)
    sampler = ds.sampler(seed, rank=r, world_size=n)  # torch sampler; sampler.set_epoch(e);
                                             # equal lengths on all ranks (wrap-around padding)
    verify_dataset(path)                     # raises CorruptShardError naming the file

Errors are :class:`drivecore.errors.StoreError` subclasses naming the file:
:class:`IncompleteDatasetError` (no manifest), :class:`CorruptShardError`,
:class:`SchemaVersionError`, :class:`DatasetMismatchError` (the output folder holds another
dataset; ``overwrite=True`` replaces it), :class:`RowError` (a row that does not fit).

Exports: :func:`export_llava` / :func:`read_llava`, :func:`export_webdataset` /
:func:`read_webdataset`. Data cards: :mod:`drivecore.cards`. CLI: :func:`shards_main`
(``verify``, ``stats``, ``card``, ``export-llava``, ``export-wds``).
"""

from __future__ import annotations

from drivecore.shards.cli import shards_main
from drivecore.shards.columns import TensorSpec
from drivecore.shards.errors import (
    CorruptShardError,
    DatasetMismatchError,
    IncompleteDatasetError,
    RowError,
    SchemaVersionError,
    ShardError,
)
from drivecore.shards.exports import export_llava, export_webdataset, read_llava, read_webdataset
from drivecore.shards.images import ImageMeta, image_id
from drivecore.shards.layout import (
    SHARDS_SCHEMA_VERSION,
    assign_split,
    read_manifest,
)
from drivecore.shards.reader import (
    EpochSampler,
    ImageStore,
    ShardDataset,
    open_dataset,
    rank_indices,
    verify_dataset,
)
from drivecore.shards.writer import DEFAULT_SPLITS, DatasetWriter, LogWriter

__all__ = [
    "DEFAULT_SPLITS",
    "SHARDS_SCHEMA_VERSION",
    "CorruptShardError",
    "DatasetMismatchError",
    "DatasetWriter",
    "EpochSampler",
    "ImageMeta",
    "ImageStore",
    "IncompleteDatasetError",
    "LogWriter",
    "RowError",
    "SchemaVersionError",
    "ShardDataset",
    "ShardError",
    "TensorSpec",
    "assign_split",
    "export_llava",
    "export_webdataset",
    "image_id",
    "open_dataset",
    "rank_indices",
    "read_llava",
    "read_manifest",
    "read_webdataset",
    "shards_main",
    "verify_dataset",
]
