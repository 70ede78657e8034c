//! A whole pre-norm transformer block's parameters (`FusedBlock`), computed on plain buffers
//! in inference (`FusedBlock::apply`; training: [`super::block_train`]).

use super::scratch::Scratch;
use super::*;

/// One pre-norm transformer block, `x + attn(ln1(x))` then `+ mlp(ln2(.))`, for the fused
/// paths. In inference mode ([`FusedBlock::forward`]) it is computed on plain buffers: five
/// allocations per block instead of one per op, the residual adds folded into the output
/// projections (the product is accumulated onto `x + bias`) and the GELU applied in place.
/// Same maths as the layer-by-layer path (tested against it).
pub(crate) struct FusedBlock<'a> {
    /// Layer norm 1 `(weight, bias, eps)`.
    pub ln1: (&'a Tensor, &'a Tensor, f64),
    /// `[q | k | v]` projection weight `[3d, d]` and bias `[3d]`.
    pub qkv: (&'a Tensor, &'a Tensor),
    /// Output projection `[d, d]`, `[d]`.
    pub out: (&'a Tensor, &'a Tensor),
    /// Layer norm 2.
    pub ln2: (&'a Tensor, &'a Tensor, f64),
    /// MLP `fc1 [h, d]`, `[h]` (tanh-GELU after it).
    pub fc1: (&'a Tensor, &'a Tensor),
    /// MLP `fc2 [d, h]`, `[d]`.
    pub fc2: (&'a Tensor, &'a Tensor),
    /// Attention heads.
    pub heads: usize,
}

impl FusedBlock<'_> {
    /// Whether every tensor is f32 on the CPU (the only case the fused paths handle).
    pub fn applies(&self, x: &Tensor, bias: Option<&Tensor>) -> bool {
        let mut ts = vec![x];
        ts.extend(self.tensors());
        ts.extend(bias);
        fused_ok(&ts)
    }

    /// The parameters in a fixed order: `ln1 w, b, qkv w, b, out w, b, ln2 w, b, fc1 w, b,
    /// fc2 w, b`.
    pub fn tensors(&self) -> [&Tensor; 12] {
        [
            self.ln1.0, self.ln1.1, self.qkv.0, self.qkv.1, self.out.0, self.out.1, self.ln2.0,
            self.ln2.1, self.fc1.0, self.fc1.1, self.fc2.0, self.fc2.1,
        ]
    }

    /// Shapes: `x: [b, t, d]`, `bias: [b, t]` -> `[b, t, d]`.
    pub fn forward(&self, x: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        check_bias(bias, b, t)?;
        let mut xs = x.flatten_all()?.to_vec1::<f32>()?;
        let bias = bias
            .map(|m| m.flatten_all()?.to_vec1::<f32>())
            .transpose()?;
        self.apply(&mut xs, (b, t, d), bias.as_deref())?;
        Ok(Tensor::from_vec(xs, (b, t, d), &candle_core::Device::Cpu)?)
    }

    /// The block applied in place to the residual stream `x [b * t * d]` (row-major
    /// `[b, t, d]`), with the additive key bias `bias [b * t]`; the work buffers come from
    /// the [`Scratch`] pool.
    pub(crate) fn apply(
        &self,
        x: &mut [f32],
        (b, t, d): (usize, usize, usize),
        bias: Option<&[f32]>,
    ) -> Result<()> {
        let (h, _) = self.fc1.0.dims2()?;
        if self.heads == 0
            || d == 0
            || t == 0
            || h == 0
            || !d.is_multiple_of(self.heads)
            || x.len() != b * t * d
            || bias.is_some_and(|m| m.len() != b * t)
        {
            return Err(crate::error::NnError::Config(format!(
                "transformer block of width {d} with {} heads got {} values for [{b}, {t}, {d}]{}",
                self.heads,
                x.len(),
                bias.map(|m| format!(" and a bias of {}", m.len()))
                    .unwrap_or_default()
            )));
        }
        let op = "valuerl-block";
        let g = self.tensors().map(Tensor::storage_and_layout);
        let v = slices(&g, op)?;
        // Attention mixes tokens only within a batch element, so the whole block runs chunk
        // by chunk of whole elements: every work buffer of a chunk stays in the core's L2
        // cache between the ops, and the chunks run in parallel (each op on one thread).
        let ch = Chunking::new(b, t);
        x.par_chunks_mut(ch.per * t * d)
            .enumerate()
            .try_for_each(|(ci, xc)| {
                let rows = ch.rows(ci);
                let bc = rows.len() / t;
                let bias = bias.map(|m| &m[rows]);
                self.apply_chunk(xc, (bc, t, d, h), bias, &v)
            })
    }

    /// [`FusedBlock::apply`] on one chunk `x [b * t * d]` of whole batch elements, the
    /// weights' slices in `v` (`ln1 w, b, qkv w, b, out w, b, ln2 w, b, fc1 w, b, fc2 w, b`).
    fn apply_chunk(
        &self,
        x: &mut [f32],
        (b, t, d, h): (usize, usize, usize, usize),
        bias: Option<&[f32]>,
        v: &[&[f32]],
    ) -> Result<()> {
        let n = b * t;
        let lin = |out: &mut [f32], residual, inp: &[f32], w, bias, k, m| {
            biased_matmul(out, residual, inp, w, bias, (n, k, m), 1)
        };
        let ln = |out: &mut [f32], inp: &[f32], w: &[f32], bb: &[f32], eps: f64| {
            super::simd::layer_norm_rows_seq(out, inp, w, bb, eps as f32)
        };
        // h = ln1(x)
        let mut hbuf = Scratch::for_overwrite(n * d);
        ln(&mut hbuf, x, v[0], v[1], self.ln1.2);
        // qkv = h Wqkv^T + bqkv
        let mut qkv = Scratch::for_overwrite(n * 3 * d);
        lin(&mut qkv, false, &hbuf, v[2], v[3], d, 3 * d)?;
        // a = attention(qkv)
        let geom = AttnGeom::new((b, t, t, d), self.heads, (3 * d, 0), (3 * d, d, 2 * d));
        let mut a = Scratch::for_overwrite(n * d);
        geom.forward_into(&mut a, (&qkv, &qkv, &qkv), bias)
            .map_err(crate::error::NnError::from)?;
        drop(qkv);
        // x += a Wo^T + bo
        lin(x, true, &a, v[4], v[5], d, d)?;
        drop(a);
        // h = ln2(x); m = gelu(h W1^T + b1); x += m W2^T + b2
        ln(&mut hbuf, x, v[6], v[7], self.ln2.2);
        let mut hid = Scratch::for_overwrite(n * h);
        lin(&mut hid, false, &hbuf, v[8], v[9], d, h)?;
        super::simd::gelu_tanh_in_place(&mut hid);
        lin(x, true, &hid, v[10], v[11], h, d)?;
        Ok(())
    }
}

/// The slices of the tensors whose storage guards are `g` (see [`storage_slice`]).
fn slices<'a>(
    g: &'a [(
        std::sync::RwLockReadGuard<'_, candle_core::Storage>,
        &Layout,
    )],
    op: &str,
) -> Result<Vec<&'a [f32]>> {
    let mut v = Vec::with_capacity(g.len());
    for (s, l) in g {
        v.push(storage_slice(s, l, op)?);
    }
    Ok(v)
}

/// `out = (residual ? out : 0) + bias + inp @ w^T` for the `n` rows of `inp [n, k]`, with
/// `w [m, k]` and `out [n, m]`: the rows start as the bias (or get it added), then the
/// product is accumulated onto them, as the linear kernel rounds it.
pub(super) fn biased_matmul(
    out: &mut [f32],
    residual: bool,
    inp: &[f32],
    w: &[f32],
    bias: &[f32],
    (n, k, m): (usize, usize, usize),
    threads: usize,
) -> Result<()> {
    out.chunks_mut(m).for_each(|r| {
        if residual {
            r.iter_mut().zip(bias).for_each(|(o, b)| *o += b)
        } else {
            r.copy_from_slice(bias)
        }
    });
    crate::gemm::matmul(
        out,
        0,
        m,
        true,
        MatRef::rows(inp, 0, n, k, k),
        MatRef::rows(w, 0, m, k, k).t(),
        threads,
    )
}

/// Rows (tokens) per chunk of [`FusedBlock::apply`]: about 1 MB of work buffers at width
/// 128, inside a core's L2 cache. Fixed, so results never depend on the thread count.
pub(crate) const CHUNK_ROWS: usize = 256;

/// How a `[b, t, d]` input is cut into chunks of whole batch elements, at most
/// [`CHUNK_ROWS`] rows each (one element per chunk where an element is longer), for
/// [`FusedBlock::apply`] and [`super::block_train`].
#[derive(Clone, Copy)]
pub(super) struct Chunking {
    /// Batch elements.
    pub b: usize,
    /// Tokens per element.
    pub t: usize,
    /// Elements per chunk (the last chunk may hold fewer).
    pub per: usize,
    /// Number of chunks.
    pub chunks: usize,
}

impl Chunking {
    pub(super) fn new(b: usize, t: usize) -> Self {
        let per = (CHUNK_ROWS / t.max(1)).max(1);
        Chunking {
            b,
            t,
            per,
            chunks: b.div_ceil(per),
        }
    }

    /// The rows (tokens) of chunk `ci`.
    pub(super) fn rows(&self, ci: usize) -> std::ops::Range<usize> {
        let start = (ci * self.per).min(self.b);
        let end = ((ci + 1) * self.per).min(self.b);
        start * self.t..end * self.t
    }
}

/// A SigLIP-style ViT ([`crate::VisionEncoder`]) on plain buffers, inference only: the patch
/// embedding with the bias and the position embedding folded into its product, the blocks
/// applied in place to one residual buffer, the final layer norm; one output tensor per call
/// instead of several per block. Same maths as the layer-by-layer path (tested against it).
pub(crate) struct EncoderInference<'a> {
    /// Patch embedding weight `[d, c * p * p]` and bias `[d]`.
    pub patch: (&'a Tensor, &'a Tensor),
    /// Position embedding `[P, d]`.
    pub position: &'a Tensor,
    /// The transformer blocks.
    pub blocks: Vec<FusedBlock<'a>>,
    /// The final layer norm.
    pub post_ln: (&'a Tensor, &'a Tensor, f64),
}

impl EncoderInference<'_> {
    /// Whether every tensor is f32 on the CPU and every block's path applies.
    pub fn applies(&self, patches: &Tensor) -> bool {
        let ts = [
            patches,
            self.patch.0,
            self.patch.1,
            self.position,
            self.post_ln.0,
            self.post_ln.1,
        ];
        crate::mode::in_inference()
            && fused_ok(&ts)
            && self.blocks.iter().all(|blk| blk.applies(patches, None))
    }

    /// Shapes: `patches [n, P, c * p * p]` (see [`crate::vit::patchify`]) -> `[n, P, d]`.
    pub fn forward(&self, patches: &Tensor) -> Result<Tensor> {
        let (n, p, k) = patches.dims3()?;
        let (d, wk) = self.patch.0.dims2()?;
        if wk != k || self.position.dims() != [p, d] || self.patch.1.dims() != [d] {
            return Err(crate::error::NnError::Config(format!(
                "vision encoder with patch weight {:?}, bias {:?} and position embedding {:?} got patches {:?}",
                self.patch.0.dims(),
                self.patch.1.dims(),
                self.position.dims(),
                patches.dims()
            )));
        }
        let patches = patches.contiguous()?;
        let op = "valuerl-vit";
        let rows = n * p;
        let mut x = Scratch::for_overwrite(rows * d);
        {
            let g = [&patches, self.patch.0, self.patch.1, self.position]
                .map(Tensor::storage_and_layout);
            let v = slices(&g, op)?;
            // x = (bias + patches W^T) + pos, rounded as the layer path rounds it (the linear
            // kernel accumulates the product onto the bias rows, then the position add).
            let threads = rayon::current_num_threads();
            biased_matmul(&mut x, false, v[0], v[1], v[2], (rows, k, d), threads)?;
            x.par_chunks_mut(p * d)
                .for_each(|img| img.iter_mut().zip(v[3]).for_each(|(o, pos)| *o += pos));
        }
        for blk in &self.blocks {
            blk.apply(&mut x, (n, p, d), None)?;
        }
        let g = [self.post_ln.0, self.post_ln.1].map(Tensor::storage_and_layout);
        let v = slices(&g, op)?;
        let mut out = vec![0f32; rows * d];
        layer_norm_rows(&mut out, &x, v[0], v[1], self.post_ln.2 as f32);
        Ok(Tensor::from_vec(out, (n, p, d), &candle_core::Device::Cpu)?)
    }
}
