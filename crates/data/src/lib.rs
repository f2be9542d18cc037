//! Everything between files on disk and a batch of tensors for GAA-TSO: the [`Sample`] type
//! every dataset reader returns, the file formats read and written ([`io`]), one reader per
//! dataset, preprocessing and augmentation, synthetic scenes, the Burn dataset and batcher
//! (docs/datasets.md), and the pictures every command draws ([`vis`]).

pub mod augment;
pub mod batcher;
pub mod burn_dataset;
pub mod datasets;
pub mod error;
pub mod io;
pub mod merge;
pub mod preprocess;
pub mod sample;
pub mod seed;
pub mod source;
pub mod synthetic;
pub mod upsample;
pub mod vis;

pub use augment::AugmentConfig;
pub use batcher::{DepthBatch, DepthBatcher};
pub use burn_dataset::{DepthDataset, OnUnreadable, SkipLog};
pub use datasets::{SourceConfig, open_all};
pub use error::DataError;
pub use preprocess::{PreprocessConfig, RangeDrop, RgbResize};
pub use sample::Sample;
pub use source::SampleSource;
