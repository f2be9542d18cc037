//! Everything between files on disk and a batch of tensors for GAA-TSO: the [`Sample`] type
//! every dataset reader returns (SPEC §3.1) and the decoders of the datasets' file formats;
//! readers, preprocessing, synthetic scenes and Burn batching build on them.

pub mod decode;
pub mod error;
pub mod sample;

pub use error::DataError;
pub use sample::Sample;
