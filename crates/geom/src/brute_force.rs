//! Brute-force references of every query in this crate: a linear scan per query, with the same
//! semantics (strict ball test, (distance, index) order, padding, fallbacks). The tests check the
//! tree-based queries against these, and the benchmark uses them as its baseline. Inputs are
//! assumed valid (the tree-based entry points validate).

use crate::ball_query::first_k_row;
use crate::cloud::sq_dist;
use crate::fps::FPS_SKIP_SQ_NORM;
use crate::neighbourhood::{Neighbourhoods, fill_row, par_rows};
use crate::scan::{enumerate, k_smallest, unpack};
use crate::three_nn::{ThreeNn, idw_weights};

/// The nearest point (lowest index on ties) and its squared distance.
pub fn nearest_one(points: &[[f32; 3]], q: &[f32; 3]) -> (u32, f32) {
    let mut found = Vec::with_capacity(1);
    k_smallest(enumerate(points), q, 1, |_| true, &mut found);
    unpack(found[0])
}

pub fn adaptive_ball_query(points: &[[f32; 3]], queries: &[[f32; 3]], radii: &[f32], k: usize) -> Neighbourhoods {
    par_rows(queries.len(), k, |i, found, idx, dist| {
        let r2 = radii[i] * radii[i];
        k_smallest(enumerate(points), &queries[i], k, |d| d < r2, found);
        fill_row(found.iter().map(|&key| unpack(key)), || nearest_one(points, &queries[i]), idx, dist)
    })
}

pub fn ball_query(points: &[[f32; 3]], queries: &[[f32; 3]], radius: f32, k: usize) -> Neighbourhoods {
    adaptive_ball_query(points, queries, &vec![radius; queries.len()], k)
}

/// [`crate::ball_query_first_k`] by a scan in index order.
pub fn ball_query_first_k(points: &[[f32; 3]], queries: &[[f32; 3]], radius: f32, k: usize) -> Neighbourhoods {
    let r2 = radius * radius;
    par_rows(queries.len(), k, |i, hits, idx, dist| {
        let q = &queries[i];
        hits.extend((0..points.len() as u64).filter(|&j| sq_dist(q, &points[j as usize]) < r2));
        first_k_row(hits, k, |j| sq_dist(q, &points[j as usize]), || nearest_one(points, q), idx, dist)
    })
}

pub fn knn(points: &[[f32; 3]], queries: &[[f32; 3]], k: usize) -> Neighbourhoods {
    par_rows(queries.len(), k, |i, found, idx, dist| {
        k_smallest(enumerate(points), &queries[i], k, |_| true, found);
        fill_row(found.iter().map(|&key| unpack(key)), || unpack(found[0]), idx, dist)
    })
}

pub fn three_nn(points: &[[f32; 3]], queries: &[[f32; 3]]) -> ThreeNn {
    idw_weights(knn(points, queries, 3))
}

/// FPS written from its definition: each step recomputes every candidate's distance to its
/// closest chosen point from scratch (O(n·m²)), then takes the argmax, lowest index on ties.
pub fn farthest_point_sample(points: &[[f32; 3]], m: usize) -> Vec<u32> {
    let mut chosen: Vec<u32> = Vec::with_capacity(m);
    if m == 0 {
        return chosen;
    }
    chosen.push(0);
    while chosen.len() < m {
        let (mut best, mut best_i) = (-1.0f32, 0u32);
        for (i, p) in points.iter().enumerate() {
            if sq_dist(p, &[0.0; 3]) <= FPS_SKIP_SQ_NORM {
                continue;
            }
            let d = chosen.iter().map(|&c| sq_dist(p, &points[c as usize])).fold(1e10f32, f32::min);
            if d > best {
                best = d;
                best_i = i as u32;
            }
        }
        chosen.push(best_i);
    }
    chosen
}
