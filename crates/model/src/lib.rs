//! Burn modules of GAA-TSO (image branch, point branch, ACA, GCMF) and their losses. Modules
//! are defined without a backend: tensors are `Tensor<D>`, the device is chosen at run time.

pub mod aca;
pub mod fusion;
pub mod image;
pub mod loss;
