//! A validated point cloud with its k-d tree (kiddo `ImmutableKdTree`), queried by the search
//! modules of this crate.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::checks::check_cloud;
use crate::error::{GeomError, Result};
use crate::lanes::{Lanes, SCAN_MAX_POINTS};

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
    /// The cloud as coordinate arrays where it is small enough to scan ([`SCAN_MAX_POINTS`]):
    /// [`PointIndex::nearest`] scans it rather than search the tree.
    lanes: Option<Lanes>,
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
        let lanes = (points.len() <= SCAN_MAX_POINTS).then(|| Lanes::new(points));
        Ok(Self { points: points.to_vec(), tree, lanes })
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

    /// The cloud's coordinate arrays, kept where it has at most [`SCAN_MAX_POINTS`] points, for
    /// the queries that scan a small cloud rather than search its tree.
    pub(crate) fn lanes(&self) -> Option<&Lanes> {
        self.lanes.as_ref()
    }

    pub(crate) fn tree(&self) -> &ImmutableKdTree<f32, 3> {
        &self.tree
    }

    /// The nearest point to `q` and its squared distance; among equidistant points the lowest
    /// index, as the brute-force scan. A cloud of up to [`SCAN_MAX_POINTS`] is scanned, eight
    /// points at a time (sixteen on AVX-512); a larger one is searched in the tree, where `hint`, any point of the
    /// cloud (for a run of queries, the previous one's answer), bounds the search: the nearest
    /// is no farther than the hint, so the branches beyond it are not visited. The answer is
    /// the same either way and with any hint (docs/performance.md, "The nearest point of an
    /// empty ball, scanned").
    pub(crate) fn nearest(&self, q: &[f32; 3], hint: Option<u32>) -> (u32, f32) {
        if let Some(lanes) = self.lanes() {
            return lanes.nearest(q);
        }
        // The two nearest: where the second lies outside the tie window of the first, the
        // first is the answer and the window's radius query (as costly as the search) is not
        // needed. With a hint, the two nearest within its distance: the bound exceeds the tie
        // window of any nearer point (its margin, 1e-4, is ten times the window's and covers
        // the tree's own rounding of distances), so a second point it leaves out lies outside
        // that window too.
        let query = || self.tree.query(q).nearest_n::<SquaredEuclidean<f32>>(TWO);
        let bounded = hint.map(|h| {
            let bound = sq_dist(q, &self.points[h as usize]) * (1.0 + 1e-4) + 2.0 * f32::MIN_POSITIVE;
            query().within(bound).execute()
        });
        let two = match bounded {
            Some(two) if !two.is_empty() => two,
            _ => query().execute(),
        };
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
