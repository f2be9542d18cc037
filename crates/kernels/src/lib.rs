//! GAA-TSO's CPU kernels, on plain slices and weight structs, with no Burn dependency.
//!
//! The network's CPU path evaluates its costliest layers here instead of as Burn ops: Burn's
//! CPU backends take each element-wise op as a pass over a whole tensor, with exp, sigmoid and
//! tanh on one core (docs/performance.md, "Where the CPU time goes"); these kernels make one
//! pass per block of rows, their products are `gemm` calls, their loops are compiled for AVX2
//! where the CPU has it, and blocks run side by side. Which layers take them, on which backend
//! and when, is decided in one place, `model::ops` (docs/design.md, "Host paths on the CPU
//! backends").
//!
//! - [`conv3x3`]: 3×3 stride-1 convolutions (the image branch, and the GRU's products);
//! - [`conv3x3_stride2`]: 3×3 stride-2 convolutions (also the transposed layers' input gradient);
//! - [`conv3x3_transposed2`]: 3×3 stride-2 transposed convolutions (also the stride-2 layers'
//!   input gradient);
//! - [`conv_grad`]: a convolution's weight gradient as one product per kernel offset;
//! - [`gru`]: GCMF's ConvGRU;
//! - [`linear_bn`]: a shared-MLP layer over rows with batch norm in training, PMP-Net's set
//!   abstractions and recurrent units;
//! - [`linear`]: a linear layer over rows and its gradients, the attention layers' projections
//!   in training;
//! - [`rows`]: how a layer over rows is cut into tasks;
//! - [`grouping`]: a set abstraction's (centre, neighbour) rows and their adjoint;
//! - [`interpolation`]: a feature propagation's three-nearest interpolation and its adjoint;
//! - [`group_max`]: the maximum over each group of rows and its adjoint, the set abstractions' pooling;
//! - [`attention`]: GCMF's linear self-attention with its projections;
//! - [`tail`]: the attention layers' merge, norms, MLP and residual;
//! - [`chunk`]: ACA's gated aggregation and the cross-attention, forward and backward;
//! - [`resample`]: bilinear up-sampling with aligned corners;
//! - [`activation`]: the logistic function, `tanh` and attention's `φ` over a tensor, and their
//!   gradients (the ConvGRU's gates and the attention's feature map in training);
//! - [`math`]: the element-wise functions and the matrix product they share;
//! - [`narrow`]: that product's kernel for outputs of 16 columns, in AVX-512;
//! - [`fresh`]: output buffers written whole without being zero-filled first;
//! - [`tile`]: element-wise loops over a row sixteen values at a time through local arrays, so
//!   that rows of two buffers the compiler cannot tell apart still run in vector lanes;
//! - [`transpose`]: the change of layout between channel-first planes and channel-last rows,
//!   eight positions by eight channels in vector registers (the host convolutions', and GCMF's
//!   tokens).
//!
//! Each kernel is tested here against its definition written out (a direct convolution, the
//! attention as a double loop, the chunk's equations in f64 and its gradients against central
//! differences) at every vector level this CPU has; `model` tests each adapter against Burn's
//! ops and tape.

pub mod activation;
pub mod attention;
pub mod chunk;
pub mod conv3x3;
pub mod conv3x3_stride2;
pub mod conv3x3_transposed2;
pub mod conv_grad;
pub mod fresh;
pub mod group_max;
pub mod grouping;
pub mod gru;
pub mod interpolation;
pub mod linear;
pub mod linear_bn;
pub mod math;
pub mod narrow;
pub mod resample;
pub mod rows;
pub mod simd;
pub mod tail;
pub mod testing;
pub mod tile;
pub mod transpose;
