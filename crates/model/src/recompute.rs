//! A function of row chunks differentiated by recomputation: the custom autodiff step behind
//! GCMF's chunked ACA + cross-attention (docs/design.md, "Fusion cost"; docs/performance.md,
//! "Recomputed chunks").
//!
//! Taped, a chunked function costs what Burn's autodiff costs per chunk: the chunks are built
//! into one graph from one thread (Burn's graph must not be built from several), so the CPU
//! backends' single-threaded element-wise ops (exp, sigmoid: docs/performance.md,
//! "Element-wise functions on one core", "flex's branchy sigmoid") run one chunk at a time,
//! and every chunk's `[len, K, w]` activations are kept for the backward pass. [`chunked_rows`] records the whole function as one step instead:
//! - forward: the chunks run without autodiff (side by side on the CPU backends) and only the
//!   inputs are kept;
//! - backward: each chunk is evaluated again on a graph of its own, from fresh leaves (its rows
//!   of the row inputs, the whole inputs, a copy of the layers), and taken backward against its
//!   rows of the output gradient; the chunks again run side by side on the CPU, each on its own
//!   graph. Row inputs' gradients are the chunks' rows; whole inputs' and parameters' are the
//!   chunks' sum. A caller that can compute a chunk's gradients by its own means hands
//!   [`chunked_rows_with`] a [`ChunkBackward`], which the backward pass asks first (GCMF's host
//!   chunk on flex, `fusion::chunk_terms`).
//! - kept: a caller may also hand it a [`ChunkKeep`], a forward that keeps what its backward
//!   needs for the chunks it chooses (GCMF: as many as its memory budget holds,
//!   `model.gcmf.kept_activations_mib`); the backward pass then gives each such chunk's
//!   [`ChunkBackward`] what was kept instead of evaluating the chunk again (docs/performance.md,
//!   "The forward's activations kept within a budget").
//!
//! The result is the taped function's, values and gradients (`tests` below; a whole ACA + GCMF
//! stage against [`Backprop::Tape`] in `tests/full_model.rs` on flex and ndarray, and in the
//! trainer's `tests/wgpu_network.rs` on wgpu): Burn computes each chunk's gradient with its own
//! autodiff, only in pieces. What changes is memory (the activations live one chunk at a
//! time per thread) and, on the CPU, how many cores the element-wise ops get.
//!
//! The step is written once for every backend `B` (`Autodiff<B, C>`, any checkpointing
//! strategy `C`); [`chunked_rows`] recognises tensors of flex, ndarray and, with the `wgpu` or
//! `cuda` feature, Burn's cubecl backend. Chunks run side by side only on the two CPU
//! backends; on a GPU one at a time (the device is the parallel part). Tensors of any other
//! backend take the taped path.

use std::any::Any;
use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
// Burn 0.22 deprecates ndarray for flex; our users name it, so it stays recognised here.
#[allow(deprecated)]
use burn::backend::NdArray;
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::ops::has_tracked_params;

/// The chunk function: `(layers, rows, whole, range) → [range.len(), C]`, where `rows` are the
/// row inputs cut to `range` and `whole` the inputs every chunk reads in full. It must be a
/// function of its arguments only (it is evaluated again in the backward pass).
pub type ChunkFn<M> = dyn Fn(&M, &[Tensor<2>], &[Tensor<2>], Range<usize>) -> Tensor<2> + Send + Sync;

/// What a [`ChunkKeep`] kept of one chunk for that chunk's [`ChunkBackward`].
pub type Kept = Box<dyn Any + Send>;

/// A chunk's forward that keeps what its gradients need, for the recomputed step's forward
/// pass: `(layers, rows, whole, range) → (output, kept)`, the output equal to the chunk
/// function's, or `None` for a chunk it keeps nothing of (the chunk function then runs). The
/// inputs are those of [`ChunkFn`], without autodiff.
pub type ChunkKeep<M> = dyn Fn(&M, &[Tensor<2>], &[Tensor<2>], Range<usize>) -> Option<(Tensor<2>, Kept)> + Send + Sync;

/// A chunk's gradients by the caller's own means, in place of Burn's autodiff through the
/// chunk function: `(layers, rows, whole, range, grad_out, kept, backward) → done`, with the
/// layers, the chunk's rows of the row inputs and the whole inputs as the leaves of the chunk's
/// local graph (autodiff), `grad_out: [range.len(), C]` the gradient of the chunk's output,
/// and `kept` what the [`ChunkKeep`] kept of this chunk in the forward pass, if it did.
/// `backward(loss)` takes a scalar of that graph backward, adds what it gives the leaves and
/// layers to the chunk's gradients, and returns Burn's gradients (to read other leaves' from).
/// Returns `false`, having called nothing, where it does not apply (the chunk function is
/// then taken backward).
pub type ChunkBackward<M> = dyn Fn(
        &M,
        &[Tensor<2>],
        &[Tensor<2>],
        Range<usize>,
        Tensor<2>,
        Option<Kept>,
        &mut dyn FnMut(Tensor<1>) -> burn::tensor::Gradients,
    ) -> bool
    + Send
    + Sync;

/// What a caller of [`chunked_rows_with`] computes by its own means: a chunk's gradients, and
/// optionally a forward that keeps what they need.
pub struct ChunkHost<M> {
    pub backward: Arc<ChunkBackward<M>>,
    pub keep: Option<Arc<ChunkKeep<M>>>,
}

/// How [`chunked_rows`] is differentiated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backprop {
    /// One custom step, recomputed chunk by chunk in the backward pass (the default).
    Recompute,
    /// Burn's autodiff through every chunk, one chunk after another: the reference the tests
    /// compare [`Backprop::Recompute`] with.
    Tape,
}

/// Parents of the custom step: row inputs, whole inputs and parameters together, padded.
const MAX_PARENTS: usize = 32;

/// Custom steps recorded so far by this process (every backend), for tests and benches that
/// check the recomputed path was taken rather than the taped fallback.
static RECORDED: AtomicUsize = AtomicUsize::new(0);

/// How many recomputed steps [`chunked_rows`] has recorded in this process.
pub fn recorded_steps() -> usize {
    RECORDED.load(Ordering::Relaxed)
}

/// `f` over row chunks of at most `chunk` rows of `rows` (each `[M, ·]`, cut as
/// [`chunk_ranges`] says), concatenated: `[M, C]`. Without autodiff the chunks run side by side
/// on the CPU backends.
pub fn chunked_rows<M>(
    layers: &M,
    rows: Vec<Tensor<2>>,
    whole: Vec<Tensor<2>>,
    chunk: usize,
    f: Arc<ChunkFn<M>>,
    backprop: Backprop,
) -> Tensor<2>
where
    M: Module + Sync + 'static,
{
    chunked_rows_with(layers, rows, whole, chunk, f, None, backprop)
}

/// [`chunked_rows`], where the recomputed step's backward pass takes each chunk's gradients
/// from `host` when it gives them ([`ChunkBackward`]), and its forward pass keeps what they
/// need where `host.keep` does ([`ChunkKeep`]).
pub fn chunked_rows_with<M>(
    layers: &M,
    rows: Vec<Tensor<2>>,
    whole: Vec<Tensor<2>>,
    chunk: usize,
    f: Arc<ChunkFn<M>>,
    host: Option<ChunkHost<M>>,
    backprop: Backprop,
) -> Tensor<2>
where
    M: Module + Sync + 'static,
{
    assert!(!rows.is_empty() && chunk > 0, "chunked_rows needs a row input and a chunk of at least one row");
    let m = rows[0].dims()[0];
    let ranges = chunk_ranges(m, chunk);
    // The layers count too (see `ops::has_tracked_params`).
    let tracked = rows.iter().chain(&whole).any(|t| t.is_autodiff()) || has_tracked_params(layers);
    let cpu = is_cpu(&rows[0]);
    if !tracked {
        return evaluate(layers, &rows, &whole, &ranges, (&*f, None), cpu).0;
    }
    if backprop == Backprop::Recompute {
        let s = Step { layers, rows: &rows, whole: &whole, ranges: &ranges, f: &f, host: &host, parallel: cpu };
        #[allow(deprecated)]
        let done = s
            .run::<Flex, NoCheckpointing>()
            .or_else(|| s.run::<Flex, BalancedCheckpointing>())
            .or_else(|| s.run::<NdArray, NoCheckpointing>())
            .or_else(|| s.run::<NdArray, BalancedCheckpointing>());
        #[cfg(any(feature = "wgpu", feature = "cuda"))]
        let done = done
            .or_else(|| s.run::<burn::backend::Cube, NoCheckpointing>())
            .or_else(|| s.run::<burn::backend::Cube, BalancedCheckpointing>());
        if let Some(out) = done {
            return out;
        }
    }
    // Taped: one graph, built from this thread.
    evaluate(layers, &rows, &whole, &ranges, (&*f, None), false).0
}

/// Chunks a function of `m` rows takes at least, where each keeps [`MIN_CHUNK_ROWS`].
const MIN_CHUNKS: usize = 4;

/// The fewest rows of a chunk cut only to give the cores work ([`MIN_CHUNKS`]).
const MIN_CHUNK_ROWS: usize = 256;

/// The chunks of `m` rows: `⌈m / chunk⌉` of them, or more where that is under [`MIN_CHUNKS`]
/// and the rows allow chunks of [`MIN_CHUNK_ROWS`], the rows shared out evenly (the first
/// `m mod n` one row longer), none longer than `chunk`. GCMF's coarse stages at the
/// benchmark's size have 1,536 and 6,144 pixels, one and three chunks of 2,048, so one core
/// ran the last chunk alone; they now take four. A function of `m` and `chunk` alone, so the
/// sums over chunks run in the same order on every machine.
pub fn chunk_ranges(m: usize, chunk: usize) -> Vec<Range<usize>> {
    if m == 0 {
        return Vec::new();
    }
    let n = m.div_ceil(chunk).max(MIN_CHUNKS.min(m / MIN_CHUNK_ROWS));
    let (len, longer) = (m / n, m % n);
    let mut start = 0;
    (0..n)
        .map(|i| {
            let end = start + len + usize::from(i < longer);
            let r = start..end;
            start = end;
            r
        })
        .collect()
}

/// Whether the tensor lives on one of Burn's CPU backends (chunks may run side by side).
#[allow(deprecated)]
fn is_cpu<const D: usize>(t: &Tensor<D>) -> bool {
    let inner = t.clone().inner();
    inner.clone().try_into_primitive::<Flex>().is_ok() || inner.try_into_primitive::<NdArray>().is_ok()
}

/// The chunks of `f`, in order or side by side, concatenated, each through `keep` where it
/// keeps that chunk, and what it kept of each chunk (`None` where nothing was kept).
fn evaluate<M: Module + Sync>(
    layers: &M,
    rows: &[Tensor<2>],
    whole: &[Tensor<2>],
    ranges: &[Range<usize>],
    (f, keep): (&ChunkFn<M>, Option<&ChunkKeep<M>>),
    parallel: bool,
) -> (Tensor<2>, Vec<Mutex<Option<Kept>>>) {
    let one = |r: &Range<usize>| {
        let cut = cut(rows, r);
        match keep.and_then(|keep| keep(layers, &cut, whole, r.clone())) {
            Some((out, kept)) => (out, Mutex::new(Some(kept))),
            None => (f(layers, &cut, whole, r.clone()), Mutex::new(None)),
        }
    };
    let (parts, kept): (Vec<Tensor<2>>, Vec<_>) =
        if parallel { ranges.par_iter().map(one).unzip() } else { ranges.iter().map(one).unzip() };
    (Tensor::cat(parts, 0), kept)
}

/// The rows `r` of each row input.
fn cut(rows: &[Tensor<2>], r: &Range<usize>) -> Vec<Tensor<2>> {
    rows.iter()
        .map(|t| {
            let c = t.dims()[1];
            t.clone().slice([r.clone(), 0..c])
        })
        .collect()
}

/// One call of [`chunked_rows`], tried against each backend in turn.
struct Step<'a, M> {
    layers: &'a M,
    rows: &'a [Tensor<2>],
    whole: &'a [Tensor<2>],
    ranges: &'a [Range<usize>],
    f: &'a Arc<ChunkFn<M>>,
    host: &'a Option<ChunkHost<M>>,
    parallel: bool,
}

impl<M: Module + Sync + 'static> Step<'_, M> {
    /// The custom step on `Autodiff<B, C>`, or `None` when the tensors are not of that backend
    /// and strategy (or there are more than [`MAX_PARENTS`] of them).
    fn run<B, C>(&self) -> Option<Tensor<2>>
    where
        B: Backend,
        C: CheckpointStrategy,
        DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
    {
        // Parents: the inputs and parameters on autodiff (the others are constants), with the
        // input each stands for (row inputs, then whole inputs, then parameters).
        let (mut parents, mut slots) = (Vec::new(), Vec::new());
        for (j, t) in self.rows.iter().chain(self.whole).enumerate() {
            if t.is_autodiff() {
                parents.push(t.clone().try_into_primitive::<Autodiff<B, C>>().ok()?);
                slots.push(j);
            }
        }
        let mut params = ParentParams::<B, C> { found: Vec::new(), shapes: Vec::new(), foreign: false };
        self.layers.visit(&mut params);
        if params.foreign {
            return None;
        }
        let n_data = self.rows.len() + self.whole.len();
        for (i, p) in params.found.into_iter().enumerate() {
            if let Some(p) = p {
                parents.push(p);
                slots.push(n_data + i);
            }
        }
        if parents.is_empty() || parents.len() > MAX_PARENTS {
            return None;
        }
        let mut guards: Vec<_> = parents.iter().map(|t| t.node()).collect();
        while guards.len() < MAX_PARENTS {
            guards.push(parents[0].node()); // padding: never given a gradient
        }
        let guards: [_; MAX_PARENTS] = guards.try_into().ok()?;

        let layers = self.layers.valid();
        let rows: Vec<Tensor<2>> = self.rows.iter().map(|t| t.clone().inner()).collect();
        let whole: Vec<Tensor<2>> = self.whole.iter().map(|t| t.clone().inner()).collect();
        let keep = self.host.as_ref().and_then(|h| h.keep.as_deref());
        let (out, kept) = evaluate(&layers, &rows, &whole, self.ranges, (&**self.f, keep), self.parallel);
        let saved = Saved {
            layers,
            rows,
            whole,
            ranges: self.ranges.to_vec(),
            f: self.f.clone(),
            grad: self.host.as_ref().map(|h| h.backward.clone()),
            kept,
            param_shapes: params.shapes,
            slots,
            parallel: self.parallel,
        };
        let out = out.try_into_primitive::<B>().ok()?;
        let out = match RecomputeChunks::<M>(std::marker::PhantomData).prepare::<C>(guards).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                RECORDED.fetch_add(1, Ordering::Relaxed);
                prep.finish(Arc::new(saved), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        Some(Tensor::from_primitive::<Autodiff<B, C>>(out))
    }
}

/// The parameters of the layers as parents of the step, in [`Module::visit`] order.
struct ParentParams<B: Backend, C: CheckpointStrategy> {
    /// `None` for a parameter without autodiff (a constant).
    found: Vec<Option<FloatTensor<Autodiff<B, C>>>>,
    shapes: Vec<Vec<usize>>,
    /// A parameter on autodiff but not on `Autodiff<B, C>` (the step then does not apply).
    foreign: bool,
}

impl<B, C> ModuleVisitor for ParentParams<B, C>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<B, C>>,
{
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        self.shapes.push(value.dims().to_vec());
        if !value.is_autodiff() {
            self.found.push(None);
            return;
        }
        match value.try_into_primitive::<Autodiff<B, C>>() {
            Ok(t) => self.found.push(Some(t)),
            Err(_) => self.foreign = true,
        }
    }
}

/// The gradients of a chunk's local graph's parameters, flattened, in [`Module::visit`] order.
struct LocalParamGrads<'a> {
    grads: &'a burn::tensor::Gradients,
    found: Vec<Option<Tensor<1>>>,
}

impl ModuleVisitor for LocalParamGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let g = param.val().grad(self.grads).map(|g| {
            let n = g.shape().num_elements();
            g.reshape([n])
        });
        self.found.push(g);
    }
}

/// What the backward pass needs: the inputs without autodiff, the layers, the chunks.
struct Saved<M> {
    layers: M,
    rows: Vec<Tensor<2>>,
    whole: Vec<Tensor<2>>,
    ranges: Vec<Range<usize>>,
    f: Arc<ChunkFn<M>>,
    grad: Option<Arc<ChunkBackward<M>>>,
    /// What the forward pass kept of each chunk ([`ChunkKeep`]), taken by the chunk's backward.
    kept: Vec<Mutex<Option<Kept>>>,
    param_shapes: Vec<Vec<usize>>,
    /// The input (row inputs, whole inputs, parameters) each parent slot stands for.
    slots: Vec<usize>,
    parallel: bool,
}

impl<M> std::fmt::Debug for Saved<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kept = self.kept.iter().filter(|k| k.lock().is_ok_and(|k| k.is_some())).count();
        f.debug_struct("Saved")
            .field("chunks", &self.ranges.len())
            .field("kept", &kept)
            .field("parallel", &self.parallel)
            .finish()
    }
}

/// One chunk's gradients: its rows of each row input, and its share of each whole input and
/// parameter (`None` where that input needs none or the chunk does not reach it).
struct ChunkGrads {
    rows: Vec<Option<Tensor<2>>>,
    whole: Vec<Option<Tensor<2>>>,
    params: Vec<Option<Tensor<1>>>,
}

impl<M: Module> Saved<M> {
    /// Chunk `i` of the ranges taken backward against `grad_out: [r.len(), C]` by
    /// [`Saved::grad`] where it applies (with what the forward kept of it), else evaluated
    /// again on a graph of its own and taken backward.
    fn chunk_grads(&self, i: usize, grad_out: Tensor<2>, wanted: &[bool]) -> ChunkGrads {
        let r = &self.ranges[i];
        // A poisoned lock is another chunk's panic, already on its way up; this chunk recomputes.
        let kept = self.kept.get(i).and_then(|k| k.lock().ok().and_then(|mut k| k.take()));
        let leaf = |t: Tensor<2>, want: bool| if want { t.autodiff().require_grad() } else { t.autodiff() };
        let rows: Vec<Tensor<2>> = cut(&self.rows, r).into_iter().zip(wanted).map(|(t, &w)| leaf(t, w)).collect();
        let whole: Vec<Tensor<2>> =
            self.whole.iter().zip(&wanted[self.rows.len()..]).map(|(t, &w)| leaf(t.clone(), w)).collect();
        let layers = self.layers.clone().train();
        let mut acc = ChunkGrads { rows: vec![None; rows.len()], whole: vec![None; whole.len()], params: Vec::new() };
        let mut backward = |loss: Tensor<1>| {
            let grads = loss.backward();
            let mut params = LocalParamGrads { grads: &grads, found: Vec::new() };
            layers.visit(&mut params);
            acc.add(rows.iter().map(|t| t.grad(&grads)), whole.iter().map(|t| t.grad(&grads)), params.found);
            grads
        };
        let done = self
            .grad
            .as_ref()
            .is_some_and(|g| g(&layers, &rows, &whole, r.clone(), grad_out.clone(), kept, &mut backward));
        if !done {
            drop(backward(((self.f)(&layers, &rows, &whole, r.clone()) * grad_out).sum()));
        }
        acc
    }
}

impl ChunkGrads {
    /// Adds one backward pass's gradients.
    fn add(
        &mut self,
        rows: impl Iterator<Item = Option<Tensor<2>>>,
        whole: impl Iterator<Item = Option<Tensor<2>>>,
        params: Vec<Option<Tensor<1>>>,
    ) {
        fn plus<const D: usize>(a: &mut Option<Tensor<D>>, b: Option<Tensor<D>>) {
            *a = match (a.take(), b) {
                (Some(x), Some(y)) => Some(x + y),
                (x, y) => x.or(y),
            };
        }
        self.rows.iter_mut().zip(rows).for_each(|(a, b)| plus(a, b));
        self.whole.iter_mut().zip(whole).for_each(|(a, b)| plus(a, b));
        if self.params.is_empty() {
            self.params = params;
        } else {
            self.params.iter_mut().zip(params).for_each(|(a, b)| plus(a, b));
        }
    }
}

/// The custom step (its state is [`Saved`]).
struct RecomputeChunks<M>(std::marker::PhantomData<fn() -> M>);

impl<M> std::fmt::Debug for RecomputeChunks<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RecomputeChunks")
    }
}

/// Sums the chunks' shares of one input, `None` when no chunk has one.
fn sum_shares<const D: usize>(shares: impl Iterator<Item = Option<Tensor<D>>>) -> Option<Tensor<D>> {
    shares.flatten().reduce(|a, b| a + b)
}

impl<B, M> Backward<B, MAX_PARENTS> for RecomputeChunks<M>
where
    B: Backend,
    M: Module + Sync + 'static,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = Arc<Saved<M>>;

    fn backward(self, ops: Ops<Self::State, MAX_PARENTS>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let s = ops.state;
        let grad = Tensor::<2>::from_primitive::<B>(grads.consume::<B>(&ops.node)); // [M, C]
        let (n_rows, n_whole) = (s.rows.len(), s.whole.len());
        let n = n_rows + n_whole + s.param_shapes.len();
        // The parent node of each input that needs a gradient.
        let mut node = vec![None; n];
        for (slot, &j) in s.slots.iter().enumerate() {
            if let Some(parent) = &ops.parents[slot] {
                node[j] = Some(parent.id);
            }
        }
        let wanted: Vec<bool> = node.iter().map(Option::is_some).collect();
        let c = grad.dims()[1];
        let one = |(i, r): (usize, &Range<usize>)| s.chunk_grads(i, grad.clone().slice([r.clone(), 0..c]), &wanted);
        let chunks: Vec<ChunkGrads> = if s.parallel {
            s.ranges.par_iter().enumerate().map(one).collect()
        } else {
            s.ranges.iter().enumerate().map(one).collect()
        };

        let mut register = |j: usize, g: FloatTensor<B>| {
            if let Some(id) = node[j] {
                grads.register::<B>(id, g);
            }
        };
        let primitive =
            |t: Tensor<2>| t.try_into_primitive::<B>().expect("invariant: the gradient is on the step's backend");
        for (i, input) in s.rows.iter().enumerate() {
            if !wanted[i] {
                continue;
            }
            let (cols, device) = (input.dims()[1], input.device());
            let parts: Vec<Tensor<2>> = chunks
                .iter()
                .zip(&s.ranges)
                .map(|(g, r)| g.rows[i].clone().unwrap_or_else(|| Tensor::zeros([r.len(), cols], &device)))
                .collect();
            register(i, primitive(Tensor::cat(parts, 0)));
        }
        // An input no chunk reaches (the ungated ACA never reads the pixels' coordinates) still
        // gets its gradient, zero: its parent node waits for one.
        let device = grad.device();
        for i in 0..n_whole {
            if wanted[n_rows + i] {
                let g = sum_shares(chunks.iter().map(|g| g.whole[i].clone()))
                    .unwrap_or_else(|| Tensor::zeros(s.whole[i].dims(), &device));
                register(n_rows + i, primitive(g));
            }
        }
        for (i, shape) in s.param_shapes.iter().enumerate() {
            if wanted[n_rows + n_whole + i] {
                let numel = shape.iter().product::<usize>();
                let g = sum_shares(chunks.iter().map(|g| g.params[i].clone()))
                    .unwrap_or_else(|| Tensor::zeros([numel], &device));
                let g = g.try_into_primitive::<B>().expect("invariant: the gradient is on the step's backend");
                register(n_rows + n_whole + i, B::float_reshape(g, shape.clone().into()));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::activation::sigmoid;
    use burn::tensor::{Device, Distribution, Int, TensorData};

    use super::*;

    #[derive(Module, Debug)]
    struct Two {
        a: Linear,
        b: Linear,
    }

    /// A chunk function with what GCMF's has: a gather of the whole inputs by chunk-dependent
    /// indices, exp and sigmoid, a product of two rows inputs, parameters used twice.
    fn chunk_fn() -> Arc<ChunkFn<Two>> {
        Arc::new(|l: &Two, rows: &[Tensor<2>], whole: &[Tensor<2>], r: Range<usize>| {
            let len = r.len();
            let n = whole[0].dims()[0];
            let idx: Vec<i64> = r.clone().flat_map(|i| [(i * 7 % n) as i64, (i * 3 % n) as i64]).collect();
            let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [2 * len]), &rows[0].device());
            let g = whole[0].clone().select(0, idx).reshape([len, 2, 4]).sum_dim(1).reshape([len, 4]);
            let h = sigmoid(l.a.forward(rows[0].clone() + g)) * rows[1].clone().exp();
            l.b.forward(h.clone() * whole[1].clone().slice([0..1, 0..4])) + l.a.forward(h)
        })
    }

    fn gradients_agree(device: Device) {
        device.seed(0xDD37); // the same draws in every run
        let dense = |shape: [usize; 2]| {
            Tensor::<2>::random(shape, Distribution::Normal(0.0, 1.0), &device.clone().inner()).into_data()
        };
        let data = [dense([23, 4]), dense([23, 4]), dense([9, 4]), dense([2, 4])];
        let layers = Two { a: LinearConfig::new(4, 4).init(&device), b: LinearConfig::new(4, 4).init(&device) };
        let weights = Tensor::<2>::from_data(dense([23, 4]), &device);
        let run = |backprop: Backprop| {
            let t: Vec<Tensor<2>> =
                data.iter().map(|d| Tensor::<2>::from_data(d.clone(), &device).require_grad()).collect();
            let out = chunked_rows(&layers, t[..2].to_vec(), t[2..].to_vec(), 5, chunk_fn(), backprop);
            let g = (out.clone() * weights.clone()).sum().backward();
            let mut all = vec![out.inner().into_data()];
            all.extend(t.iter().map(|x| x.grad(&g).expect("every input reaches the output").into_data()));
            for p in [&layers.a.weight, &layers.b.weight] {
                all.push(p.val().grad(&g).expect("parameter gradient").into_data());
            }
            all.push(layers.a.bias.as_ref().unwrap().val().grad(&g).unwrap().into_data());
            all
        };
        let before = recorded_steps();
        let fast = run(Backprop::Recompute);
        assert!(recorded_steps() > before, "the recomputed step was not taken");
        let taped = run(Backprop::Tape);
        for (i, (a, b)) in fast.iter().zip(&taped).enumerate() {
            let (a, b) = (a.try_to_vec::<f32>().unwrap(), b.try_to_vec::<f32>().unwrap());
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "tensor {i}: {x} vs {y}");
            }
        }
    }

    #[test]
    fn recomputed_chunks_equal_the_tape_on_flex() {
        gradients_agree(Device::flex().autodiff());
    }

    #[test]
    fn recomputed_chunks_equal_the_tape_under_balanced_checkpointing() {
        gradients_agree(Device::flex().autodiff().gradient_checkpointing());
    }

    #[test]
    fn recomputed_chunks_equal_the_tape_on_ndarray() {
        gradients_agree(crate::test_ndarray::ndarray_device().autodiff());
    }

    /// The chunks cover the rows in order, none longer than asked, their lengths within one of
    /// each other; a function of few rows still makes four chunks where they hold 256 rows.
    #[test]
    fn chunks_cover_the_rows_evenly() {
        let lens = |m, c| chunk_ranges(m, c).iter().map(|r| r.len()).collect::<Vec<_>>();
        assert_eq!(lens(23, 5), [5, 5, 5, 4, 4]);
        assert_eq!(lens(1536, 2048), [384; 4]);
        assert_eq!(lens(6144, 2048), [1536; 4]);
        assert_eq!(lens(24_576, 2048), [2048; 12]);
        assert_eq!(lens(600, 2048), [300, 300]);
        assert_eq!(lens(100, 2048), [100]);
        assert!(chunk_ranges(0, 8).is_empty());
        for (m, c) in [(1, 1), (76_800, 2048), (5000, 7), (1023, 1000)] {
            let r = chunk_ranges(m, c);
            assert_eq!((r[0].start, r[r.len() - 1].end), (0, m));
            assert!(r.windows(2).all(|w| w[0].end == w[1].start));
            let (lo, hi) = (r.iter().map(|r| r.len()).min().unwrap(), r.iter().map(|r| r.len()).max().unwrap());
            assert!(hi <= c && hi - lo <= 1 && lo > 0, "{m} rows in chunks of {c}: {lo}..{hi}");
        }
    }

    /// A [`ChunkKeep`] that keeps the first two chunks of five: each kept value reaches the
    /// backward of the chunk it was kept for, the other chunks' backward gets none, and the
    /// gradients are still the tape's (the backward here declines, so Burn's autodiff runs).
    #[test]
    fn what_the_forward_keeps_reaches_the_same_chunks_backward() {
        let device = Device::flex().autodiff();
        device.seed(0x50AA); // the same draws in every run
        let layers = Two { a: LinearConfig::new(4, 4).init(&device), b: LinearConfig::new(4, 4).init(&device) };
        let data: Vec<_> = [23, 23, 9, 2]
            .map(|n| Tensor::<2>::random([n, 4], Distribution::Default, &device.clone().inner()).into_data())
            .into();
        let f = chunk_fn();
        let keep: Arc<ChunkKeep<Two>> = {
            let f = f.clone();
            Arc::new(move |l: &Two, rows: &[Tensor<2>], whole: &[Tensor<2>], r: Range<usize>| {
                (r.start < 10).then(|| (f(l, rows, whole, r.clone()), Box::new(r.start) as Kept))
            })
        };
        let seen = Arc::new(Mutex::new(Vec::new()));
        let backward: Arc<ChunkBackward<Two>> = {
            let seen = seen.clone();
            Arc::new(
                move |_: &Two, _: &[Tensor<2>], _: &[Tensor<2>], r: Range<usize>, _, kept: Option<Kept>, _: &mut _| {
                    let kept = kept.and_then(|k| k.downcast::<usize>().ok()).map(|k| *k);
                    seen.lock().unwrap().push((r.start, kept));
                    false
                },
            )
        };
        let run = |host: Option<ChunkHost<Two>>, backprop| {
            let t: Vec<Tensor<2>> =
                data.iter().map(|d| Tensor::<2>::from_data(d.clone(), &device).require_grad()).collect();
            let out = chunked_rows_with(&layers, t[..2].to_vec(), t[2..].to_vec(), 5, f.clone(), host, backprop);
            let g = (out.clone() * out.clone()).sum().backward();
            let mut all = vec![out.inner().into_data().try_to_vec::<f32>().unwrap()];
            all.extend(t.iter().map(|x| x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap()));
            all.push(layers.a.weight.val().grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap());
            all
        };
        let kept = run(Some(ChunkHost { backward, keep: Some(keep) }), Backprop::Recompute);
        let mut seen = seen.lock().unwrap().clone();
        seen.sort();
        assert_eq!(seen, [(0, Some(0)), (5, Some(5)), (10, None), (15, None), (19, None)]);
        let taped = run(None, Backprop::Tape);
        for (i, (a, b)) in kept.iter().zip(&taped).enumerate() {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "tensor {i}: {x} vs {y}");
            }
        }
    }

    /// Inputs moved onto the autodiff device (`to_device` keeps flex's primitive, so they read
    /// as untracked) with tracked layers: the recomputed step is still taken, and the layers get
    /// their gradients both ways.
    #[test]
    fn untracked_inputs_with_tracked_layers_give_parameter_gradients() {
        let (flex, ad) = (Device::flex(), Device::flex().autodiff());
        flex.seed(0xD567); // the same draws in every run
        let layers = Two { a: LinearConfig::new(4, 4).init(&ad), b: LinearConfig::new(4, 4).init(&ad) };
        let t = |n: usize| Tensor::<2>::random([n, 4], Distribution::Default, &flex).to_device(&ad);
        let (rows, whole) = (vec![t(11), t(11)], vec![t(9), t(2)]);
        for backprop in [Backprop::Recompute, Backprop::Tape] {
            let before = recorded_steps();
            let out = chunked_rows(&layers, rows.clone(), whole.clone(), 4, chunk_fn(), backprop);
            if backprop == Backprop::Recompute {
                assert!(recorded_steps() > before, "the recomputed step was not taken");
            }
            let g = out.sum().backward();
            assert!(layers.a.weight.val().grad(&g).is_some(), "{backprop:?}: no gradient for the layers");
        }
    }
}
