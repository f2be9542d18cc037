//! Geometry for GAA-TSO, with no Burn dependency: the pinhole camera model and back-projection
//! (paper Eqs. (1)–(2)), and neighbour search on a k-d tree (kiddo `ImmutableKdTree`) for the
//! point branch and ACA: adaptive-radius ball query (Eq. (4)), fixed-radius ball query, KNN,
//! three-NN interpolation weights, Chamfer correspondences and farthest point sampling.
//!
//! Batched queries run in parallel on the current rayon pool and return flat `[M × K]` buffers
//! ([`Neighbourhoods`]) that become Burn tensors without reshuffling. Every bad input (empty
//! cloud, NaN coordinates, K = 0, negative radius, …) is a [`GeomError`], never a panic.

pub mod backproject;
pub mod ball_query;
pub mod brute_force;
mod candidates;
pub mod chamfer;
pub mod checks;
pub mod cloud;
pub mod error;
pub mod fps;
pub mod intrinsics;
pub mod knn;
mod lanes;
pub mod neighbourhood;
pub mod pose;
mod scan;
pub mod seed;
pub mod simd;
pub mod three_nn;
pub mod tiled;

pub use backproject::{BackProjected, back_project_depth, back_project_depth_into, is_valid_depth};
pub use ball_query::{adaptive_ball_query, ball_query, ball_query_first_k};
pub use chamfer::{Correspondences, correspondences, correspondences_indexed};
pub use checks::{MAX_K, MAX_NEIGHBOUR_SLOTS};
pub use cloud::{PointIndex, sq_dist};
pub use error::{GeomError, Result};
pub use fps::farthest_point_sample;
pub use intrinsics::Intrinsics;
pub use knn::{knn, knn_with_layout, nearest};
pub use neighbourhood::Neighbourhoods;
pub use pose::Pose;
pub use simd::{SimdLevel, detected_simd_level, set_simd_level, simd_level};
pub use three_nn::{ThreeNn, three_nn};
pub use tiled::QueryLayout;
