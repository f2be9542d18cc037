//! Everything between files on disk and a batch of tensors for GAA-TSO: the [`Sample`] type
//! every dataset reader returns, the decoders of the datasets' file formats, one
//! reader per dataset, preprocessing and augmentation, synthetic scenes, and the Burn
//! dataset and batcher (docs/datasets.md).

pub mod atomic;
pub mod augment;
pub mod batcher;
pub mod dataset;
pub mod datasets;
pub mod decode;
pub mod error;
pub mod merge;
pub mod panel;
pub mod preprocess;
pub mod sample;
pub mod seed;
pub mod source;
pub mod synthetic;
pub mod upsample;

pub use augment::AugmentConfig;
pub use batcher::{DepthBatch, DepthBatcher};
pub use dataset::{DepthDataset, OnUnreadable, SkipLog};
pub use datasets::{SourceConfig, open_all};
pub use error::DataError;
pub use preprocess::{PreprocessConfig, RgbResize};
pub use sample::Sample;
pub use source::SampleSource;
