//! The one error type of `geom`: every bad input is reported, none panics.

use thiserror::Error;

/// What went wrong in a geometric operation. Each variant names the offending argument.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GeomError {
    /// A neighbour search or sampling was asked of a cloud with no points.
    #[error("the point cloud is empty: a neighbour search needs at least one point")]
    EmptyCloud,
    /// A point of the searched cloud has a NaN or infinite coordinate.
    #[error("point {index} of the cloud has a non-finite coordinate {point:?}")]
    NonFinitePoint { index: usize, point: [f32; 3] },
    /// A query point has a NaN or infinite coordinate.
    #[error("query {index} has a non-finite coordinate {point:?}")]
    NonFiniteQuery { index: usize, point: [f32; 3] },
    /// `k` (neighbours per query) was 0.
    #[error("k = 0: a neighbour query must ask for at least one neighbour")]
    ZeroK,
    /// `k` is above [`MAX_K`](crate::MAX_K).
    #[error("k = {k}: at most {max} neighbours per query")]
    KTooLarge { k: usize, max: usize },
    /// `queries × k` rows would exceed [`MAX_NEIGHBOUR_SLOTS`](crate::MAX_NEIGHBOUR_SLOTS).
    #[error("{queries} queries × k = {k} neighbours is more than the {max} slots one search may return")]
    TooManySlots { queries: usize, k: usize, max: usize },
    /// A radius was negative, NaN or infinite.
    #[error("radius {index} is {radius}: radii must be finite and >= 0")]
    BadRadius { index: usize, radius: f32 },
    /// The per-query radii do not match the queries one to one.
    #[error("{queries} queries but {radii} radii: give one radius per query")]
    RadiusCountMismatch { queries: usize, radii: usize },
    /// A farthest-point sample larger than the cloud was requested.
    #[error("cannot sample {requested} points by FPS from a cloud of {available}")]
    SampleTooLarge { requested: usize, available: usize },
    /// A depth buffer does not hold `width × height` values.
    #[error("depth buffer holds {len} values but the image is {width}×{height} = {expected}")]
    DepthSize { len: usize, width: usize, height: usize, expected: usize },
    /// A camera parameter is unusable (non-finite, or a focal length of 0 or below).
    #[error("camera parameter `{name}` is {value}: {why}")]
    BadCamera { name: &'static str, value: f64, why: &'static str },
    /// Intrinsics that cannot belong to a frame of this size (those of another resolution, say).
    #[error("the intrinsics (fx {fx}, fy {fy}, cx {cx}, cy {cy}) do not fit the {width}×{height} frame: {why}")]
    FrameMismatch { fx: f32, fy: f32, cx: f32, cy: f32, width: usize, height: usize, why: String },
    /// A camera-to-world matrix is not a finite rigid transform.
    #[error("camera-to-world matrix is not usable: {0}")]
    BadExtrinsic(&'static str),
    /// The k-d tree could not be built.
    #[error("k-d tree construction failed: {0}")]
    Tree(String),
}

/// Shorthand used throughout the crate.
pub type Result<T> = std::result::Result<T, GeomError>;
