//! High-throughput batch reconstruction (`dimer batch`): many items in, one folder of finished
//! assets per item out, resumable and shardable.
//!
//! * `inputs`: one reader per input kind (views folder, zero123++ v1.2 grids, Kiss3DGen
//!   bundles), all decoding to cameras + world normals + masks (+ RGB).
//! * `jobs`: the manifest (JSONL or CSV) or folder of items, and the `--shard i/n` partition
//!   with its Slurm / Kubernetes defaults.
//! * `resume`: input+option hashes, staging and the atomic commit of an item's folder.
//! * `run`: the reader → GPU → writer pipeline, per-item reports and the batch summary.
//! * `preview`: the per-item preview, thumbnails and the contact sheet.
//!
//! docs/batch.md is the user's guide (manifest format, outputs, cluster recipes).

pub mod inputs;
pub mod jobs;
pub mod preview;
pub mod resume;
pub mod run;

pub use inputs::{read_item, Decoded, InputKind, InputOptions, ItemSource};
pub use jobs::{discover, Item, Shard};
pub use run::{bake, network_init, run_batch, run_batch_on, BatchOptions, BatchSummary, Colors, Format, Mode, Row};
