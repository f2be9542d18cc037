//! Everything between files on disk and a batch of tensors for GAA-TSO: the [`Sample`] type
//! every dataset reader returns (SPEC §3.1); readers, preprocessing, synthetic scenes and Burn
//! batching build on it.

pub mod error;
pub mod sample;

pub use error::DataError;
pub use sample::Sample;
