//! A whole pre-norm transformer block as one autograd op for training ([`block_train`]): the
//! forward pass keeps its activations on plain buffers and the backward pass is written out.
//!
//! Why: composed from the per-layer kernels, one training block is about a dozen autograd
//! nodes, and candle's backward gives every node's input a zeroed gradient tensor that the
//! incoming gradient is then added to, on top of a freshly allocated output per op; `perf` of
//! value training put that bookkeeping (memset, the adds, fresh pages zeroed by the kernel) at
//! about a tenth of a step (BENCHMARKS.md). Here the block is one node. The forward pass runs
//! chunk by chunk of whole batch elements, as [`FusedBlock::apply`] does in inference, and
//! keeps its activations in one pooled buffer; the backward pass runs chunk by chunk too,
//! each of a fixed number of groups of chunks summing its own weight gradients, and the
//! groups' sums are added in group order, so results never depend on the number of threads.

use std::sync::Mutex;

use super::block::{biased_matmul, Chunking, FusedBlock};
use super::scratch::Scratch;
use super::simd::{
    gelu_tanh_bwd_in_place, gelu_tanh_into, layer_norm_bwd_rows_seq, layer_norm_rows_seq,
};
use super::*;
use crate::error::NnError;

/// Parameter tensors of a block, in [`FusedBlock::tensors`] order.
const PARAMS: usize = 12;

/// Most groups of chunks whose weight gradients are summed separately in the backward pass
/// (its parallelism). Fixed, so the sums never depend on the thread count.
const GROUPS: usize = 8;

/// The block `x + attn(ln1(x))`, then `+ mlp(ln2(.))` (tanh-GELU), as one op with its own
/// backward pass to `x` and to every parameter of `blk`. Same maths as the layer-by-layer
/// path (tested against it, values and gradients).
///
/// Shapes: `x: [b, t, d]`, `bias: [b, t]` (additive key bias, see
/// [`crate::ops::mask_to_bias`]) -> `[b, t, d]`.
pub(crate) fn block_train(
    blk: &FusedBlock<'_>,
    x: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, t, d) = x.dims3()?;
    check_bias(bias, b, t)?;
    let (hid, _) = blk.fc1.0.dims2()?;
    let tensors = blk.tensors();
    let shapes = param_shapes(d, hid);
    let bad_shape = tensors
        .iter()
        .zip(&shapes)
        .any(|(p, s)| p.dims() != s.as_slice());
    if blk.heads == 0 || d == 0 || t == 0 || hid == 0 || !d.is_multiple_of(blk.heads) || bad_shape {
        return Err(NnError::Config(format!(
            "transformer block of width {d}, MLP width {hid} and {} heads got parameters {:?}",
            blk.heads,
            tensors
                .iter()
                .map(|p| p.dims().to_vec())
                .collect::<Vec<_>>()
        )));
    }
    let flat = tensors
        .iter()
        .map(|p| p.flatten_all())
        .collect::<candle_core::Result<Vec<_>>>()?;
    let params = Tensor::cat(&flat, 0)?;
    let op = BlockTrainOp {
        heads: blk.heads,
        d,
        hid,
        eps: (blk.ln1.2 as f32, blk.ln2.2 as f32),
        bias: bias.map(Tensor::contiguous).transpose()?,
        saved: Mutex::new(None),
    };
    Ok(x.contiguous()?.apply_op2(&params, op)?)
}

/// The shapes of the block's parameters for width `d` and MLP width `hid`: layer norm 1
/// weight and bias, `[q | k | v]` weight and bias, output projection, layer norm 2, `fc1`,
/// `fc2`.
fn param_shapes(d: usize, hid: usize) -> [Vec<usize>; PARAMS] {
    [
        vec![d],
        vec![d],
        vec![3 * d, d],
        vec![3 * d],
        vec![d, d],
        vec![d],
        vec![d],
        vec![d],
        vec![hid, d],
        vec![hid],
        vec![d, hid],
        vec![d],
    ]
}

/// The number of values of each parameter (see [`param_shapes`]).
fn param_lens(d: usize, hid: usize) -> [usize; PARAMS] {
    param_shapes(d, hid).map(|s| s.iter().product())
}

/// The widths of the activations kept per row, in the order they are stored within a chunk
/// (each a `[rows, width]` region): `h1 = ln1(x)`, `qkv`, the attention output `a`,
/// `x1 = x + a Wo^T + bo`, `h2 = ln2(x1)`, `u = h2 W1^T + b1`, `m = gelu(u)`.
fn act_widths(d: usize, hid: usize) -> [usize; 7] {
    [d, 3 * d, d, d, d, hid, hid]
}

/// `buf` split into consecutive pieces of the given lengths (which must sum to at most its
/// length).
fn split_mut<const N: usize>(buf: &mut [f32], lens: [usize; N]) -> [&mut [f32]; N] {
    let mut rest = buf;
    lens.map(|len| {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
        rest = tail;
        head
    })
}

/// [`split_mut`] of a shared slice.
fn split<const N: usize>(buf: &[f32], lens: [usize; N]) -> [&[f32]; N] {
    let mut rest = buf;
    lens.map(|len| {
        let (head, tail) = rest.split_at(len);
        rest = tail;
        head
    })
}

/// `dst[j] += sum_rows(m)[j]` for the rows (length `dst.len()`) of `m`, in row order.
fn add_col_sums(dst: &mut [f32], m: &[f32]) {
    for row in m.chunks(dst.len().max(1)) {
        dst.iter_mut().zip(row).for_each(|(a, v)| *a += v);
    }
}

/// `dst = lhs rhs` (or `+=`, `accumulate`) for the row-major `dst` of row length `cols`.
fn mm(
    dst: &mut [f32],
    cols: usize,
    accumulate: bool,
    (lhs, rhs): (MatRef<'_>, MatRef<'_>),
    threads: usize,
) -> candle_core::Result<()> {
    crate::gemm::matmul(dst, 0, cols, accumulate, lhs, rhs, threads).map_err(msg)
}

/// The row-major `[rows, cols]` matrix `s`.
fn mat(s: &[f32], rows: usize, cols: usize) -> MatRef<'_> {
    MatRef::rows(s, 0, rows, cols, cols)
}

/// [`block_train`]'s op. Inputs: `x [b, t, d]` and the flat parameter vector (the
/// [`FusedBlock::tensors`] flattened and concatenated).
struct BlockTrainOp {
    heads: usize,
    d: usize,
    hid: usize,
    /// Layer norm epsilons (1, 2).
    eps: (f32, f32),
    /// `[b, t]` additive key bias, contiguous.
    bias: Option<Tensor>,
    /// The forward pass's activations for the backward pass: chunk after chunk, each chunk
    /// region by region (see [`act_widths`]).
    saved: Mutex<Option<Scratch>>,
}

impl BlockTrainOp {
    fn geom(&self, bc: usize, t: usize) -> AttnGeom {
        let d = self.d;
        AttnGeom::new((bc, t, t, d), self.heads, (3 * d, 0), (3 * d, d, 2 * d))
    }

    /// The parameters' slices of the flat vector `p`, after checking its length.
    fn params<'a>(&self, p: &'a [f32], op: &str) -> candle_core::Result<[&'a [f32]; PARAMS]> {
        let lens = param_lens(self.d, self.hid);
        let total: usize = lens.iter().sum();
        if p.len() != total {
            return Err(candle_core::Error::Msg(format!(
                "{op}: {} parameter values for a block that has {total}",
                p.len()
            )));
        }
        Ok(split(p, lens))
    }

    /// The forward pass of one chunk of `bc` elements: `x` in, `y` out, the activations
    /// into `acts`.
    fn forward_chunk(
        &self,
        (x, y, acts): (&[f32], &mut [f32], &mut [f32]),
        (bc, t): (usize, usize),
        bias: Option<&[f32]>,
        p: &[&[f32]; PARAMS],
        threads: usize,
    ) -> candle_core::Result<()> {
        let (d, hid, rc) = (self.d, self.hid, bc * t);
        let [h1, qkv, a, x1, h2, u, m] = split_mut(acts, act_widths(d, hid).map(|w| w * rc));
        let lin = |out: &mut [f32], residual, inp: &[f32], i: usize, (k, n)| {
            biased_matmul(out, residual, inp, p[i], p[i + 1], (rc, k, n), threads).map_err(msg)
        };
        layer_norm_rows_seq(h1, x, p[0], p[1], self.eps.0);
        lin(qkv, false, h1, 2, (d, 3 * d))?;
        self.geom(bc, t).forward_into(a, (qkv, qkv, qkv), bias)?;
        x1.copy_from_slice(x);
        lin(x1, true, a, 4, (d, d))?;
        layer_norm_rows_seq(h2, x1, p[6], p[7], self.eps.1);
        lin(u, false, h2, 8, (d, hid))?;
        gelu_tanh_into(m, u);
        y.copy_from_slice(x1);
        lin(y, true, m, 10, (hid, d))
    }

    /// The backward pass of one chunk of `bc` elements: from the incoming gradient `g`, the
    /// input `x` and the saved activations `acts`, writes `dx` and adds the chunk's parameter
    /// gradients to `dp` (laid out as the flat parameter vector); `work` holds at least
    /// `rows * (hid + 6 d)` values.
    fn backward_chunk(
        &self,
        (g, x, acts): (&[f32], &[f32], &[f32]),
        (dx, dp, work): (&mut [f32], &mut [f32], &mut [f32]),
        (bc, t): (usize, usize),
        bias: Option<&[f32]>,
        p: &[&[f32]; PARAMS],
        threads: usize,
    ) -> candle_core::Result<()> {
        let (d, hid, rc) = (self.d, self.hid, bc * t);
        let [h1, qkv, a, x1, h2, u, m] = split(acts, act_widths(d, hid).map(|w| w * rc));
        let [dm, dh, dx1, da, dqkv] =
            split_mut(work, [rc * hid, rc * d, rc * d, rc * d, rc * 3 * d]);
        let [dln1w, dln1b, dwqkv, dbqkv, dwo, dbo, dln2w, dln2b, dw1, db1, dw2, db2] =
            split_mut(dp, param_lens(d, hid));
        // y = x1 + m W2^T + b2: dW2 += g^T m, db2 += sum g, dm = g W2.
        add_col_sums(db2, g);
        mm(
            dw2,
            hid,
            true,
            (mat(g, rc, d).t(), mat(m, rc, hid)),
            threads,
        )?;
        mm(dm, hid, false, (mat(g, rc, d), mat(p[10], d, hid)), threads)?;
        // m = gelu(u): du = dm gelu'(u), in place.
        gelu_tanh_bwd_in_place(dm, u);
        // u = h2 W1^T + b1: dW1 += du^T h2, db1 += sum du, dh2 = du W1.
        add_col_sums(db1, dm);
        mm(
            dw1,
            d,
            true,
            (mat(dm, rc, hid).t(), mat(h2, rc, d)),
            threads,
        )?;
        mm(dh, d, false, (mat(dm, rc, hid), mat(p[8], hid, d)), threads)?;
        // h2 = ln2(x1), and the residual: dx1 = ln2'(dh2) + g.
        layer_norm_bwd_rows_seq(dx1, x1, dh, p[6], self.eps.1, (dln2w, dln2b));
        dx1.iter_mut().zip(g).for_each(|(a, b)| *a += b);
        // x1 = x + a Wo^T + bo: dWo += dx1^T a, dbo += sum dx1, da = dx1 Wo.
        add_col_sums(dbo, dx1);
        mm(dwo, d, true, (mat(dx1, rc, d).t(), mat(a, rc, d)), threads)?;
        mm(da, d, false, (mat(dx1, rc, d), mat(p[4], d, d)), threads)?;
        // a = attention(qkv): dqkv, element by element, the weights recomputed.
        let geom = self.geom(bc, t);
        for (bi, o) in dqkv.chunks_mut(t * 3 * d).enumerate() {
            let grads = geom.backward_batch((qkv, qkv, qkv), da, bias, bi)?;
            interleave_rows(o, &grads, &[0, 1, 2], &[d, d, d]);
        }
        // qkv = h1 Wqkv^T + bqkv: dWqkv += dqkv^T h1, dbqkv += sum dqkv, dh1 = dqkv Wqkv.
        add_col_sums(dbqkv, dqkv);
        mm(
            dwqkv,
            d,
            true,
            (mat(dqkv, rc, 3 * d).t(), mat(h1, rc, d)),
            threads,
        )?;
        mm(
            dh,
            d,
            false,
            (mat(dqkv, rc, 3 * d), mat(p[2], 3 * d, d)),
            threads,
        )?;
        // h1 = ln1(x), and the residual: dx = ln1'(dh1) + dx1.
        layer_norm_bwd_rows_seq(dx, x, dh, p[0], self.eps.0, (dln1w, dln1b));
        dx.iter_mut().zip(&*dx1).for_each(|(a, b)| *a += b);
        Ok(())
    }
}

impl CustomOp2 for BlockTrainOp {
    fn name(&self) -> &'static str {
        "valuerl-block-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (x, p) = (slice(s1, l1, op)?, slice(s2, l2, op)?);
        let (b, t, d) = l1.shape().dims3()?;
        if d != self.d {
            return Err(candle_core::Error::Msg(format!(
                "{op}: input width {d}, block width {}",
                self.d
            )));
        }
        let p = self.params(p, op)?;
        let ch = Chunking::new(b, t);
        let width: usize = act_widths(self.d, self.hid).iter().sum();
        let mut acts = Scratch::for_overwrite(b * t * width);
        let mut y = vec![0f32; b * t * d];
        let threads = (rayon::current_num_threads() / ch.chunks.max(1)).max(1);
        with_bias(&self.bias, op, |bias| {
            acts.par_chunks_mut(ch.per * t * width)
                .zip(y.par_chunks_mut(ch.per * t * d))
                .zip(x.par_chunks(ch.per * t * d))
                .enumerate()
                .try_for_each(|(ci, ((ac, yc), xc))| {
                    let rows = ch.rows(ci);
                    let bias = bias.map(|m| &m[rows.clone()]);
                    let bc = rows.len() / t;
                    self.forward_chunk((xc, yc, ac), (bc, t), bias, &p, threads)
                })
        })?;
        let mut saved = self
            .saved
            .lock()
            .map_err(|_| candle_core::Error::Msg(format!("{op}: activations lock poisoned")))?;
        *saved = Some(acts);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let op = "valuerl-block-train-bwd";
        let g = grad.contiguous()?;
        let (b, t, d) = x.dims3()?;
        let (sx, lx) = x.storage_and_layout();
        let (sp, lp) = params.storage_and_layout();
        let (sg, lg) = g.storage_and_layout();
        let xd = storage_slice(&sx, lx, op)?;
        let p = self.params(storage_slice(&sp, lp, op)?, op)?;
        let gd = storage_slice(&sg, lg, op)?;
        let saved = self
            .saved
            .lock()
            .map_err(|_| candle_core::Error::Msg(format!("{op}: activations lock poisoned")))?;
        let width: usize = act_widths(self.d, self.hid).iter().sum();
        let acts = match saved.as_ref() {
            Some(a) if a.len() == b * t * width && gd.len() == b * t * d => &a[..],
            _ => {
                return Err(candle_core::Error::Msg(format!(
                    "{op}: no activations of a forward pass over [{b}, {t}, {d}]"
                )))
            }
        };
        let ch = Chunking::new(b, t);
        let per_group = ch.chunks.div_ceil(GROUPS).max(1);
        let groups = ch.chunks.div_ceil(per_group).max(1);
        let np: usize = param_lens(self.d, self.hid).iter().sum();
        let mut partials = vec![0f32; groups * np];
        let mut dx = vec![0f32; b * t * d];
        let threads = (rayon::current_num_threads() / groups).max(1);
        let work_len = ch.per * t * (self.hid + 6 * self.d);
        with_bias(&self.bias, op, |bias| {
            partials
                .par_chunks_mut(np)
                .zip(dx.par_chunks_mut(per_group * ch.per * t * d))
                .enumerate()
                .try_for_each(|(gi, (dp, dxg))| {
                    let mut work = Scratch::for_overwrite(work_len);
                    for (k, dxc) in dxg.chunks_mut(ch.per * t * d).enumerate() {
                        let rows = ch.rows(gi * per_group + k);
                        let bc = rows.len() / t;
                        let inputs = (
                            &gd[rows.start * d..rows.end * d],
                            &xd[rows.start * d..rows.end * d],
                            &acts[rows.start * width..rows.end * width],
                        );
                        let bias = bias.map(|m| &m[rows.clone()]);
                        self.backward_chunk(
                            inputs,
                            (dxc, dp, &mut work),
                            (bc, t),
                            bias,
                            &p,
                            threads,
                        )?;
                    }
                    Ok(())
                })
        })?;
        // The groups' parameter gradients, summed in group order.
        let (first, rest) = partials.split_at_mut(np);
        for part in rest.chunks(np) {
            first.iter_mut().zip(part).for_each(|(a, v)| *a += v);
        }
        let dp = partials[..np].to_vec();
        let dev = candle_core::Device::Cpu;
        Ok((
            Some(Tensor::from_vec(dx, x.shape().clone(), &dev)?),
            Some(Tensor::from_vec(dp, params.shape().clone(), &dev)?),
        ))
    }
}
