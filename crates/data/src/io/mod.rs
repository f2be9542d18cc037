//! Files: the decoders of every format the datasets and users hand us ([`decode`]: PNG, JPEG,
//! EXR, NPY, YAML, each behind the pixel limit), the writers of every format we hand back
//! ([`encode`]: depth as 16-bit PNG, NPY and EXR, point clouds as PLY, intrinsics as NPY), and
//! the atomic write they all go through ([`atomic`]), checkpoints and reports included.

pub mod atomic;
pub mod decode;
pub mod encode;
