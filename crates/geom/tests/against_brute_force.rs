//! Every tree-based query equals its brute-force reference, on random clouds and degenerate ones.
//!
//! Rows must be identical: indices, distances (both sides score with `geom::sq_dist`, and break
//! ties by index) and counts; on top, the indices are checked to point at points at the reported
//! distance, distinct among the true neighbours, and padding repeats the nearest.

use geom::{GeomError, Neighbourhoods, PointIndex, QueryLayout, brute_force, sq_dist};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

fn random_cloud(rng: &mut StdRng, n: usize, extent: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            [rng.random_range(-extent..extent), rng.random_range(-extent..extent), rng.random_range(0.3..0.3 + extent)]
        })
        .collect()
}

fn assert_same(what: &str, points: &[[f32; 3]], queries: &[[f32; 3]], got: &Neighbourhoods, want: &Neighbourhoods) {
    assert_eq!(got.k, want.k, "{what}: k");
    assert_eq!(got.len(), queries.len(), "{what}: rows");
    for (i, q) in queries.iter().enumerate() {
        assert_eq!(got.counts[i], want.counts[i], "{what}: count of query {i}");
        assert_eq!(got.row_sq_dists(i), want.row_sq_dists(i), "{what}: distances of query {i}");
        assert_eq!(got.row(i), want.row(i), "{what}: indices of query {i}");
        let row = got.row(i);
        for (slot, (&j, &d)) in row.iter().zip(got.row_sq_dists(i)).enumerate() {
            assert_eq!(sq_dist(q, &points[j as usize]), d, "{what}: query {i} slot {slot}");
        }
        let real = got.counts[i] as usize;
        let mut distinct = row[..real].to_vec();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), real, "{what}: query {i} repeats a true neighbour");
        // Padding repeats the nearest.
        assert!(row[real.max(1)..].iter().all(|&j| j == row[0]), "{what}: query {i} padding {row:?}");
    }
}

/// As [`assert_same`] for the first-K query, whose rows are in index order: each row is the
/// lowest in-ball indices, increasing, padded with the first hit.
fn assert_same_first_k(
    what: &str,
    points: &[[f32; 3]],
    queries: &[[f32; 3]],
    r: f32,
    got: &Neighbourhoods,
    want: &Neighbourhoods,
) {
    assert_eq!(got, want, "{what}");
    for (i, q) in queries.iter().enumerate() {
        let real = got.counts[i] as usize;
        let row = got.row(i);
        let inside: Vec<u32> = (0..points.len() as u32).filter(|&j| sq_dist(q, &points[j as usize]) < r * r).collect();
        assert_eq!(real, inside.len().min(got.k), "{what}: count of query {i}");
        assert_eq!(&row[..real], &inside[..real], "{what}: query {i} takes the first hits in index order");
        if real > 0 {
            assert!(row[real..].iter().all(|&j| j == row[0]), "{what}: query {i} pads with the first hit");
        } else {
            assert!(row.iter().all(|&j| j == brute_force::nearest_one(points, q).0), "{what}: empty ball of {i}");
        }
        for (&j, &d) in row.iter().zip(got.row_sq_dists(i)) {
            assert_eq!(sq_dist(q, &points[j as usize]), d, "{what}: query {i} distance of {j}");
        }
    }
}

fn check_all(what: &str, points: &[[f32; 3]], queries: &[[f32; 3]], k: usize, rng: &mut StdRng) {
    let index = PointIndex::new(points).unwrap();
    let radii: Vec<f32> = queries.iter().map(|_| rng.random_range(0.0..0.15)).collect();
    // The layout changes only how queries are tiled: every layout must give the same rows.
    for layout in [QueryLayout::list(), QueryLayout::image(7), QueryLayout::image(1), QueryLayout::image(10_000)] {
        let what = format!("{what} {layout:?}");
        let got = geom::adaptive_ball_query(&index, queries, &radii, k, layout).unwrap();
        let want = brute_force::adaptive_ball_query(points, queries, &radii, k);
        assert_same(&format!("{what} adaptive"), points, queries, &got, &want);

        for r in [0.0, 0.05, 0.2] {
            let got = geom::ball_query(&index, queries, r, k, layout).unwrap();
            let want = brute_force::ball_query(points, queries, r, k);
            assert_same(&format!("{what} ball r={r}"), points, queries, &got, &want);
        }

        let got = geom::knn_with_layout(&index, queries, k, layout).unwrap();
        if layout == QueryLayout::list() {
            for r in [0.0, 0.05, 0.2, 1.0] {
                let got = geom::ball_query_first_k(&index, queries, r, k).unwrap();
                let want = brute_force::ball_query_first_k(points, queries, r, k);
                assert_same_first_k(&format!("{what} first-k r={r}"), points, queries, r, &got, &want);
            }
        }
        let want = brute_force::knn(points, queries, k);
        assert_same(&format!("{what} knn"), points, queries, &got, &want);
    }

    let got = geom::three_nn(&index, queries).unwrap();
    let want = brute_force::three_nn(points, queries);
    for (i, (g, w)) in got.weights.chunks(3).zip(want.weights.chunks(3)).enumerate() {
        for j in 0..3 {
            assert!((g[j] - w[j]).abs() <= 1e-5, "{what} three_nn query {i}: {g:?} vs {w:?}");
        }
        assert!((g.iter().sum::<f32>() - 1.0).abs() < 1e-5, "{what} three_nn weights of {i} sum to 1");
    }

    let (idx, d) = geom::nearest(&index, queries).unwrap();
    for (i, q) in queries.iter().enumerate() {
        assert_eq!((idx[i], d[i]), brute_force::nearest_one(points, q), "{what} nearest {i}");
    }

    // The Chamfer loss's correspondences both ways (scanned for clouds up to 4,096 points).
    if !queries.is_empty() {
        let c = geom::correspondences(queries, points).unwrap();
        for (i, q) in queries.iter().enumerate() {
            assert_eq!((c.a_to_b[i], c.a_to_b_sq[i]), brute_force::nearest_one(points, q), "{what} query {i} to cloud");
        }
        for (j, p) in points.iter().enumerate() {
            assert_eq!(
                (c.b_to_a[j], c.b_to_a_sq[j]),
                brute_force::nearest_one(queries, p),
                "{what} point {j} to queries"
            );
        }
    }
}

#[test]
fn random_clouds() {
    let mut rng = StdRng::seed_from_u64(7);
    // K = 100 on 3,000 points: balls of more than 64 points and rows longer than 64. 5,000
    // points: above the size up to which the first-K query scans instead of asking the tree.
    for (n, m, k) in [(2048, 500, 16), (300, 200, 32), (50, 100, 8), (1000, 300, 1), (3000, 60, 100), (5000, 80, 32)] {
        let points = random_cloud(&mut rng, n, 0.5);
        let queries = random_cloud(&mut rng, m, 0.5);
        check_all(&format!("n={n} k={k}"), &points, &queries, k, &mut rng);
    }
}

#[test]
fn image_ordered_queries() {
    // A 40×30 "depth map" of a tilted plane with a bump, back-projected; the cloud is a random
    // subset. Queries are every pixel, row-major, as ACA issues them.
    let k = geom::Intrinsics::new(40.0, 40.0, 20.0, 15.0).unwrap();
    let depth: Vec<f32> = (0..30 * 40)
        .map(|i| {
            let (u, v) = ((i % 40) as f32, (i / 40) as f32);
            let bump = if (u - 20.0).powi(2) + (v - 15.0).powi(2) < 36.0 { -0.1 } else { 0.0 };
            0.6 + 0.01 * v + bump
        })
        .collect();
    let all = geom::back_project_depth(&depth, 40, 30, &k, None).unwrap().points;
    let mut rng = StdRng::seed_from_u64(6);
    let cloud: Vec<[f32; 3]> = (0..300).map(|_| all[rng.random_range(0..all.len())]).collect();
    check_all("image", &cloud, &all, 16, &mut rng);
    let index = PointIndex::new(&cloud).unwrap();
    let radii: Vec<f32> = all.iter().map(|_| rng.random_range(0.05..0.1)).collect();
    let got = geom::adaptive_ball_query(&index, &all, &radii, 16, QueryLayout::image(40)).unwrap();
    assert_same("image 40 wide", &cloud, &all, &got, &brute_force::adaptive_ball_query(&cloud, &all, &radii, 16));
}

#[test]
fn duplicate_points() {
    let mut rng = StdRng::seed_from_u64(8);
    let base = random_cloud(&mut rng, 40, 0.2);
    // Every point four times, plus a block of exact copies of one point.
    let mut points: Vec<_> = base.iter().flat_map(|p| std::iter::repeat_n(*p, 4)).collect();
    points.extend(std::iter::repeat_n(base[3], 100));
    let mut queries = random_cloud(&mut rng, 100, 0.2);
    queries.extend_from_slice(&base[..10]);
    check_all("duplicates", &points, &queries, 16, &mut rng);
}

#[test]
fn equal_distances_from_distinct_points() {
    // A lattice with a power-of-two spacing: every coordinate and difference is exact, so a
    // query on or between lattice points is at exactly the same distance from many distinct
    // points (ties that must be broken by index, whatever order a search meets them in).
    let h = 1.0 / 32.0;
    let mut points = Vec::new();
    for a in -6..=6 {
        for b in -6..=6 {
            for c in 0..=4 {
                points.push([a as f32 * h, b as f32 * h, 0.5 + c as f32 * h]);
            }
        }
    }
    // Shuffle, so that index order differs from any spatial order.
    let mut rng = StdRng::seed_from_u64(12);
    for i in (1..points.len()).rev() {
        points.swap(i, rng.random_range(0..=i));
    }
    let mut queries = points[..60].to_vec();
    queries.extend((0..60).map(|i| {
        let [x, y, z] = points[i];
        [x + 0.5 * h, y, z + 0.5 * h]
    }));
    for k in [4, 16, 40] {
        check_all(&format!("lattice k={k}"), &points, &queries, k, &mut rng);
    }
}

#[test]
fn every_simd_level_gives_the_same_rows() {
    // The level is process-wide, so other tests may run on any of them meanwhile: all are exact.
    let mut rng = StdRng::seed_from_u64(13);
    let points = random_cloud(&mut rng, 2048, 0.3);
    let mut dup = points[..500].to_vec();
    dup.extend_from_within(..200);
    let queries = random_cloud(&mut rng, 400, 0.3);
    for level in geom::SimdLevel::available() {
        assert_eq!(geom::set_simd_level(level), level);
        // k ≤ 8 scans the cloud (one point, or insertions into a short row), more takes the
        // tiled query.
        for k in [1, 3, 16, 70] {
            check_all(&format!("{level:?} k={k}"), &points, &queries, k, &mut rng);
            check_all(&format!("{level:?} duplicates k={k}"), &dup, &queries, k, &mut rng);
        }
    }
    geom::set_simd_level(geom::detected_simd_level());
}

#[test]
fn identical_points_at_the_origin() {
    // Every zero-depth pixel of a naive back-projection lands on the origin.
    let points = vec![[0.0f32; 3]; 5000];
    let mut rng = StdRng::seed_from_u64(9);
    let queries = random_cloud(&mut rng, 50, 0.5);
    check_all("identical", &points, &queries, 16, &mut rng);
    let fps = geom::farthest_point_sample(&points, 512).unwrap();
    assert_eq!(fps, vec![0; 512], "every candidate is skipped: the reference repeats index 0");
}

#[test]
fn single_point_cloud() {
    let points = vec![[0.1, 0.2, 0.5]];
    let mut rng = StdRng::seed_from_u64(10);
    let queries = random_cloud(&mut rng, 30, 0.3);
    check_all("single", &points, &queries, 16, &mut rng);
    let t = geom::three_nn(&PointIndex::new(&points).unwrap(), &queries).unwrap();
    assert!(t.weights.chunks(3).all(|w| w == [1.0, 0.0, 0.0]));
}

#[test]
fn all_points_outside_every_ball() {
    let mut rng = StdRng::seed_from_u64(11);
    // 200 points: the nearest point of an empty ball is scanned for; 6,000: searched in the
    // tree, each search bounded by the previous empty ball's answer. The larger cloud holds
    // duplicates (equidistant points, the lowest index wins) and its queries lie on a grid
    // (neighbours whose nearest points tie or are near each other).
    for n in [200, 6000] {
        let mut points = random_cloud(&mut rng, n, 0.2);
        if n > 4096 {
            points.extend_from_within(..300);
        }
        // Queries far from the cloud: every ball is empty, every row is the nearest point
        // repeated.
        let mut queries: Vec<[f32; 3]> =
            random_cloud(&mut rng, 40, 0.2).iter().map(|q| [q[0] + 5.0, q[1], q[2]]).collect();
        queries.extend((0..60).map(|i| [1.0 + (i % 10) as f32 * 0.01, 0.5 + (i / 10) as f32 * 0.01, 0.0]));
        let index = PointIndex::new(&points).unwrap();
        let nb = geom::ball_query(&index, &queries, 0.1, 16, QueryLayout::list()).unwrap();
        for (i, q) in queries.iter().enumerate() {
            assert_eq!(nb.counts[i], 0);
            let (j, d) = brute_force::nearest_one(&points, q);
            assert!(nb.row(i).iter().all(|&x| x == nb.row(i)[0]));
            assert_eq!(nb.row_sq_dists(i), vec![d; 16].as_slice());
            assert_eq!(sq_dist(q, &points[j as usize]), d);
        }
        check_all(&format!("outside, {n} points"), &points, &queries, 16, &mut rng);
    }
}

#[test]
fn k_larger_than_the_cloud() {
    let mut rng = StdRng::seed_from_u64(12);
    let points = random_cloud(&mut rng, 5, 0.1);
    let queries = random_cloud(&mut rng, 20, 0.1);
    check_all("k>n", &points, &queries, 16, &mut rng);
    let nb = geom::knn(&PointIndex::new(&points).unwrap(), &queries, 16).unwrap();
    assert!(nb.counts.iter().all(|&c| c == 5));
}

#[test]
fn adaptive_radius_is_per_query() {
    // A line of points 1 cm apart; the same query with radius 2.5 cm and 4.5 cm.
    let points: Vec<[f32; 3]> = (0..20).map(|i| [i as f32 * 0.01, 0.0, 1.0]).collect();
    let index = PointIndex::new(&points).unwrap();
    let q = [0.1, 0.0, 1.0];
    let nb = geom::adaptive_ball_query(&index, &[q, q], &[0.025, 0.045], 16, QueryLayout::list()).unwrap();
    assert_eq!(nb.counts, vec![5, 9]);
    assert_eq!(nb.row(0)[0], 10);
    assert_eq!(&nb.row(1)[..1], &[10]);
}

#[test]
fn farthest_point_sampling_matches_its_definition() {
    let mut rng = StdRng::seed_from_u64(13);
    let points = random_cloud(&mut rng, 400, 0.5);
    let fast = geom::farthest_point_sample(&points, 64).unwrap();
    assert_eq!(fast, brute_force::farthest_point_sample(&points, 64));
    assert_eq!(fast[0], 0);
    let mut distinct = fast.clone();
    distinct.sort_unstable();
    distinct.dedup();
    assert_eq!(distinct.len(), 64, "distinct points give distinct samples");
    // 2,048 → 512 → 128, as in PMP-Net's set abstraction.
    let cloud = random_cloud(&mut rng, 2048, 0.5);
    let s512 = geom::farthest_point_sample(&cloud, 512).unwrap();
    let sub: Vec<[f32; 3]> = s512.iter().map(|&i| cloud[i as usize]).collect();
    let s128 = geom::farthest_point_sample(&sub, 128).unwrap();
    assert_eq!((s512.len(), s128.len()), (512, 128));
    assert_eq!(s128, brute_force::farthest_point_sample(&sub, 128));
}

#[test]
fn fps_skips_points_at_the_origin_after_the_first() {
    let points = vec![[0.0, 0.0, 0.0], [0.0, 0.0, 0.01], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]];
    let s = geom::farthest_point_sample(&points, 3).unwrap();
    assert_eq!(s[0], 0);
    assert!(!s[1..].contains(&1), "{s:?}");
}

#[test]
fn chamfer_correspondences() {
    let mut rng = StdRng::seed_from_u64(14);
    let a = random_cloud(&mut rng, 300, 0.5);
    let b = random_cloud(&mut rng, 200, 0.5);
    let c = geom::correspondences(&a, &b).unwrap();
    assert_eq!((c.a_to_b.len(), c.b_to_a.len()), (300, 200));
    for (i, p) in a.iter().enumerate() {
        assert_eq!((c.a_to_b[i], c.a_to_b_sq[i]), brute_force::nearest_one(&b, p));
    }
    for (i, p) in b.iter().enumerate() {
        assert_eq!((c.b_to_a[i], c.b_to_a_sq[i]), brute_force::nearest_one(&a, p));
    }
    assert_eq!(geom::correspondences(&a, &a).unwrap().chamfer_sq(), 0.0);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let good = vec![[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]];
    let index = PointIndex::new(&good).unwrap();
    let q = [[0.0, 0.0, 1.0]];
    assert_eq!(PointIndex::new(&[]).unwrap_err(), GeomError::EmptyCloud);
    assert!(matches!(
        PointIndex::new(&[[0.0, f32::NAN, 1.0]]).unwrap_err(),
        GeomError::NonFinitePoint { index: 0, .. }
    ));
    assert_eq!(geom::knn(&index, &q, 0).unwrap_err(), GeomError::ZeroK);
    assert_eq!(geom::ball_query(&index, &q, 0.1, 0, QueryLayout::list()).unwrap_err(), GeomError::ZeroK);
    // K is bounded, and so is queries × K (checked before anything is allocated).
    let e = geom::knn(&index, &q, geom::MAX_K + 1).unwrap_err();
    assert_eq!(e, GeomError::KTooLarge { k: geom::MAX_K + 1, max: geom::MAX_K });
    assert!(e.to_string().contains(&format!("at most {}", geom::MAX_K)), "{e}");
    assert!(matches!(geom::ball_query_first_k(&index, &q, 0.1, usize::MAX).unwrap_err(), GeomError::KTooLarge { .. }));
    let many = vec![q[0]; geom::MAX_NEIGHBOUR_SLOTS / geom::MAX_K + 1];
    assert!(matches!(
        geom::adaptive_ball_query(&index, &many, &vec![0.1; many.len()], geom::MAX_K, QueryLayout::list()).unwrap_err(),
        GeomError::TooManySlots { k: geom::MAX_K, .. }
    ));
    assert!(matches!(
        geom::ball_query(&index, &q, -0.1, 4, QueryLayout::list()).unwrap_err(),
        GeomError::BadRadius { .. }
    ));
    assert!(matches!(
        geom::ball_query(&index, &q, f32::NAN, 4, QueryLayout::list()).unwrap_err(),
        GeomError::BadRadius { .. }
    ));
    let e = geom::adaptive_ball_query(&index, &[q[0], q[0]], &[0.1, -1.0], 4, QueryLayout::list()).unwrap_err();
    assert_eq!(e, GeomError::BadRadius { index: 1, radius: -1.0 });
    assert!(e.to_string().contains("radius 1"), "{e}");
    assert!(matches!(
        geom::adaptive_ball_query(&index, &q, &[0.1, 0.1], 4, QueryLayout::list()).unwrap_err(),
        GeomError::RadiusCountMismatch { queries: 1, radii: 2 }
    ));
    let nan_q = [[0.0, 0.0, 1.0], [f32::INFINITY, 0.0, 0.0]];
    assert!(matches!(geom::knn(&index, &nan_q, 2).unwrap_err(), GeomError::NonFiniteQuery { index: 1, .. }));
    assert!(matches!(geom::three_nn(&index, &nan_q).unwrap_err(), GeomError::NonFiniteQuery { index: 1, .. }));
    assert!(geom::correspondences(&good, &[]).is_err());
    assert_eq!(geom::farthest_point_sample(&[], 4).unwrap_err(), GeomError::EmptyCloud);
    assert!(matches!(geom::farthest_point_sample(&good, 3).unwrap_err(), GeomError::SampleTooLarge { .. }));
    assert!(geom::farthest_point_sample(&[[f32::NAN, 0.0, 0.0]], 1).is_err());
    assert!(geom::farthest_point_sample(&good, 0).unwrap().is_empty());
    assert_eq!(geom::ball_query_first_k(&index, &q, 0.1, 0).unwrap_err(), GeomError::ZeroK);
    assert!(matches!(geom::ball_query_first_k(&index, &q, -1.0, 4).unwrap_err(), GeomError::BadRadius { .. }));
    assert!(matches!(geom::ball_query_first_k(&index, &q, f32::NAN, 4).unwrap_err(), GeomError::BadRadius { .. }));
    assert!(matches!(
        geom::ball_query_first_k(&index, &nan_q, 0.1, 4).unwrap_err(),
        GeomError::NonFiniteQuery { index: 1, .. }
    ));
    // No queries is not an error: an empty result.
    assert!(geom::knn(&index, &[], 4).unwrap().is_empty());
}
