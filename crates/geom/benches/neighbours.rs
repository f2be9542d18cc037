//! Neighbour-search benchmark (`cargo bench -p geom`).
//!
//! The ACA workload of one full-resolution stage: 76,800 queries (one per pixel of 320×240)
//! against a cloud of 2,048 points, K = 16, radii from 0.05 to 0.1 m, on a tabletop scene (a
//! tilted table plane plus spherical and box-like object clusters, metres, camera frame). The
//! tree-based query runs on one thread and on all threads, beside the brute-force scan on the
//! same pools (the tree query with the image layout it gets from ACA, and with the layout-free
//! list tiling); then the image-tile query on one thread with each vector instruction set the
//! CPU has ([`geom::SimdLevel`]); FPS 2,048 → 512 and the tree build are timed too; and PMP-Net's
//! searches at the synthetic benchmark's 1,024 points on one thread beside the brute-force scans.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use geom::{Intrinsics, PointIndex, QueryLayout, back_project_depth, brute_force};
use rayon::ThreadPoolBuilder;
use std::hint::black_box;

const W: usize = 320;
const H: usize = 240;

/// A deterministic xorshift stream in [0, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// Ray-cast depth of a table plane (nearer at the bottom of the image) with six spheres on it.
fn tabletop_depth(k: &Intrinsics) -> Vec<f32> {
    let spheres = [
        ([-0.15f32, 0.05, 0.80], 0.06f32),
        ([0.05, 0.02, 0.75], 0.05),
        ([0.18, 0.08, 0.85], 0.07),
        ([-0.05, 0.12, 0.65], 0.04),
        ([0.12, -0.05, 0.95], 0.08),
        ([-0.22, -0.02, 0.92], 0.05),
    ];
    let mut depth = vec![0.0; W * H];
    for v in 0..H {
        for u in 0..W {
            let ray = [(u as f32 - k.cx) / k.fx, (v as f32 - k.cy) / k.fy, 1.0];
            // Table: y = 0.15 + 0.45·(1 − z) … a plane tilted towards the camera.
            let mut z = (0.15 + 0.45) / (ray[1] + 0.45);
            if !(0.3..=1.5).contains(&z) {
                z = 1.5;
            }
            for (c, r) in spheres {
                // |t·ray − c|² = r², nearest t.
                let a = ray.iter().map(|x| x * x).sum::<f32>();
                let b = -2.0 * ray.iter().zip(c).map(|(x, y)| x * y).sum::<f32>();
                let cc = c.iter().map(|x| x * x).sum::<f32>() - r * r;
                let disc = b * b - 4.0 * a * cc;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / (2.0 * a);
                    if t > 0.0 && t < z {
                        z = t;
                    }
                }
            }
            depth[v * W + u] = z;
        }
    }
    depth
}

struct Workload {
    cloud: Vec<[f32; 3]>,
    queries: Vec<[f32; 3]>,
    radii: Vec<f32>,
}

fn workload() -> Workload {
    let k = Intrinsics::new(230.25, 307.0, 160.5, 119.667).unwrap();
    let depth = tabletop_depth(&k);
    let all = back_project_depth(&depth, W, H, &k, None).unwrap().points;
    let mut rng = Lcg(0x9e3779b97f4a7c15);
    // 2,048 points sampled uniformly from the pixels, as the data loader does.
    let cloud = (0..2048).map(|_| all[(rng.next() * all.len() as f32) as usize % all.len()]).collect();
    // Queries: every pixel, with predicted-depth noise of ±1 cm.
    let queries = all.iter().map(|p| [p[0], p[1], p[2] + (rng.next() - 0.5) * 0.02]).collect();
    let radii = all.iter().map(|_| 0.05 + 0.05 * rng.next()).collect();
    Workload { cloud, queries, radii }
}

fn bench(c: &mut Criterion) {
    let wl = workload();
    let index = PointIndex::new(&wl.cloud).unwrap();
    let threads = rayon::current_num_threads();
    let one = ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let all = ThreadPoolBuilder::new().num_threads(threads).build().unwrap();

    let mut g = c.benchmark_group("adaptive_query_76800x2048_k16");
    g.sample_size(10);
    for (name, pool) in [("1 thread", &one), (&*format!("{threads} threads"), &all)] {
        g.bench_function(BenchmarkId::new("kd-tree image-tiles", name), |b| {
            let layout = QueryLayout::image(W);
            b.iter(|| {
                pool.install(|| {
                    geom::adaptive_ball_query(&index, black_box(&wl.queries), &wl.radii, 16, layout).unwrap()
                })
            })
        });
        g.bench_function(BenchmarkId::new("kd-tree list-tiles", name), |b| {
            let layout = QueryLayout::list();
            b.iter(|| {
                pool.install(|| {
                    geom::adaptive_ball_query(&index, black_box(&wl.queries), &wl.radii, 16, layout).unwrap()
                })
            })
        });
        g.bench_function(BenchmarkId::new("brute-force", name), |b| {
            b.iter(|| {
                pool.install(|| brute_force::adaptive_ball_query(&wl.cloud, black_box(&wl.queries), &wl.radii, 16))
            })
        });
    }
    g.finish();

    // The image-tile query on one thread with each vector instruction set this CPU has.
    let mut g = c.benchmark_group("adaptive_query_simd_levels");
    g.sample_size(10);
    for level in geom::SimdLevel::available() {
        g.bench_function(BenchmarkId::new("kd-tree image-tiles 1 thread", format!("{level:?}")), |b| {
            geom::set_simd_level(level);
            let layout = QueryLayout::image(W);
            b.iter(|| {
                one.install(|| {
                    geom::adaptive_ball_query(&index, black_box(&wl.queries), &wl.radii, 16, layout).unwrap()
                })
            })
        });
    }
    geom::set_simd_level(geom::detected_simd_level());
    g.finish();

    // Empty balls: every pixel's ball (1 cm) misses the cloud, so each query falls back to its
    // nearest point (ACA's rule for an empty ball). Near: the predicted depth 3 cm behind the
    // surface, as over an object whose raw depth is missing. Far: 1–2 m behind it, drawn per
    // pixel, as on the `full_model` bench's random inputs (its tiles split down to few pixels).
    // One thread.
    let mut g = c.benchmark_group("adaptive_query_empty_balls_76800x2048");
    g.sample_size(10);
    for (name, behind, spread) in [("near", 0.03f32, 0.0f32), ("far", 1.0, 1.0)] {
        let mut rng = Lcg(0x51ed_2701);
        let queries: Vec<[f32; 3]> = wl
            .queries
            .iter()
            .map(|p| {
                let z = p[2] + behind + spread * rng.next();
                [p[0] * z / p[2], p[1] * z / p[2], z] // along the pixel's ray
            })
            .collect();
        let radii = vec![0.01; queries.len()];
        g.bench_function(BenchmarkId::new("kd-tree image-tiles 1 thread", name), |b| {
            let layout = QueryLayout::image(W);
            b.iter(|| {
                one.install(|| geom::adaptive_ball_query(&index, black_box(&queries), &radii, 16, layout).unwrap())
            })
        });
    }
    g.finish();

    // PMP-Net's first set abstraction: 512 FPS centres of the 2,048-point cloud, r = 0.2 m,
    // K = 32, grouped as PointNet++'s kernel does (first K in index order) and by the K nearest.
    let centres: Vec<[f32; 3]> =
        geom::farthest_point_sample(&wl.cloud, 512).unwrap().iter().map(|&i| wl.cloud[i as usize]).collect();
    let mut g = c.benchmark_group("sa_grouping_512x2048_k32");
    g.sample_size(20);
    g.bench_function("brute-force first-k", |b| {
        b.iter(|| brute_force::ball_query_first_k(&wl.cloud, black_box(&centres), 0.2, 32))
    });
    g.bench_function("kd-tree first-k", |b| {
        b.iter(|| geom::ball_query_first_k(&index, black_box(&centres), 0.2, 32).unwrap())
    });
    g.bench_function("kd-tree nearest", |b| {
        b.iter(|| geom::ball_query(&index, black_box(&centres), 0.2, 32, QueryLayout::list()).unwrap())
    });
    g.finish();

    // PMP-Net's searches at the synthetic benchmark's size (the training step of issue 33):
    // a cloud of 1,024 points, FPS to 512, the first set abstraction's grouping (r = 0.2 m,
    // K = 32), the first feature propagation's three nearest (1,024 queries in the 512
    // centres) and one direction of the Chamfer loss's nearest (1,024 in 1,024), each beside
    // the brute-force reference on one thread.
    let small: Vec<[f32; 3]> = wl.cloud.iter().step_by(2).copied().collect();
    let small_index = PointIndex::new(&small).unwrap();
    let fps: Vec<[f32; 3]> =
        geom::farthest_point_sample(&small, 512).unwrap().iter().map(|&i| small[i as usize]).collect();
    let fps_index = PointIndex::new(&fps).unwrap();
    let mut g = c.benchmark_group("pmp_1024_points_1_thread");
    g.sample_size(20);
    g.bench_function("fps_1024_to_512", |b| {
        b.iter(|| one.install(|| geom::farthest_point_sample(black_box(&small), 512).unwrap()))
    });
    g.bench_function("fps_1024_to_512 brute-force", |b| {
        b.iter(|| one.install(|| brute_force::farthest_point_sample(black_box(&small), 512)))
    });
    g.bench_function("first_k_512_queries", |b| {
        b.iter(|| one.install(|| geom::ball_query_first_k(&small_index, black_box(&fps), 0.2, 32).unwrap()))
    });
    g.bench_function("first_k_512_queries brute-force", |b| {
        b.iter(|| one.install(|| brute_force::ball_query_first_k(&small, black_box(&fps), 0.2, 32)))
    });
    g.bench_function("three_nn_1024_in_512", |b| {
        b.iter(|| one.install(|| geom::three_nn(&fps_index, black_box(&small)).unwrap()))
    });
    g.bench_function("three_nn_1024_in_512 brute-force", |b| {
        b.iter(|| one.install(|| brute_force::three_nn(&fps, black_box(&small))))
    });
    g.bench_function("nearest_1024_in_1024", |b| {
        b.iter(|| one.install(|| geom::knn(&small_index, black_box(&small), 1).unwrap()))
    });
    g.bench_function("nearest_1024_in_1024 brute-force", |b| {
        b.iter(|| one.install(|| brute_force::knn(&small, black_box(&small), 1)))
    });
    // The Chamfer loss's correspondences: the scan both ways against the two one-way scans
    // (their trees built beforehand, as the scan needs none), between the cloud and the other
    // half of the workload's points.
    let other: Vec<[f32; 3]> = wl.cloud.iter().skip(1).step_by(2).copied().collect();
    let other_index = PointIndex::new(&other).unwrap();
    g.bench_function("chamfer_1024_both_ways", |b| {
        b.iter(|| one.install(|| geom::correspondences(black_box(&small), &other).unwrap()))
    });
    g.bench_function("chamfer_1024_both_ways two one-way scans", |b| {
        b.iter(|| {
            one.install(|| {
                (geom::nearest(&other_index, black_box(&small)).unwrap(), geom::nearest(&small_index, &other).unwrap())
            })
        })
    });
    g.finish();

    let mut g = c.benchmark_group("cloud_2048");
    g.bench_function("fps_2048_to_512", |b| b.iter(|| geom::farthest_point_sample(black_box(&wl.cloud), 512).unwrap()));
    g.bench_function("tree_build", |b| b.iter(|| PointIndex::new(black_box(&wl.cloud)).unwrap()));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
