//! A validated point cloud with its k-d tree (kiddo `ImmutableKdTree`), queried by the search
//! modules of this crate.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::checks::check_cloud;
use crate::error::{GeomError, Result};

const TWO: std::num::NonZeroUsize = std::num::NonZeroUsize::new(2).unwrap();

/// Squared Euclidean distance, evaluated the same way everywhere in the crate (tree queries are
/// re-scored with it), so results are bit-identical to the brute-force references.
#[inline(always)]
pub fn sq_dist(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

/// The searched cloud: at least one point, every coordinate finite. Duplicate points are fine
/// (a cloud of identical points is a valid, if degenerate, cloud).
pub struct PointIndex {
    points: Vec<[f32; 3]>,
    tree: ImmutableKdTree<f32, 3>,
}

impl std::fmt::Debug for PointIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PointIndex").field("points", &self.points.len()).finish()
    }
}

impl PointIndex {
    /// Validates the cloud and builds its tree. Errors: [`GeomError::EmptyCloud`],
    /// [`GeomError::NonFinitePoint`] (filter invalid depth before building, see
    /// [`crate::back_project_depth`]).
    pub fn new(points: &[[f32; 3]]) -> Result<Self> {
        check_cloud(points)?;
        let tree = ImmutableKdTree::new_from_slice(points).map_err(|e| GeomError::Tree(format!("{e:?}")))?;
        Ok(Self { points: points.to_vec(), tree })
    }

    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: an index is never built from an empty cloud.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub(crate) fn tree(&self) -> &ImmutableKdTree<f32, 3> {
        &self.tree
    }

    /// The nearest point to `q` and its squared distance; among equidistant points the lowest
    /// index, as the brute-force scan.
    pub(crate) fn nearest(&self, q: &[f32; 3]) -> (u32, f32) {
        // The two nearest: where the second lies outside the tie window of the first, the
        // first is the answer and the window's radius query (as costly as the search) is not
        // needed.
        let two = self.tree.query(q).nearest_n::<SquaredEuclidean<f32>>(TWO).execute();
        let Some(first) = two.first() else { unreachable!("an index is never built from an empty cloud") };
        let hit = first.item;
        let d = sq_dist(q, &self.points[hit as usize]);
        let probe = d * (1.0 + 1e-5) + f32::MIN_POSITIVE;
        if two.get(1).is_none_or(|second| second.distance > probe) {
            return (hit, d);
        }
        let ties = self.tree.query(q).within::<SquaredEuclidean<f32>>(probe).unsorted().execute();
        ties.iter()
            .map(|h| (h.item, sq_dist(q, &self.points[h.item as usize])))
            .chain(std::iter::once((hit, d)))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
            .unwrap_or((hit, d))
    }
}
