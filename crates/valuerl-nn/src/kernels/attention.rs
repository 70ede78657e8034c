//! Multi-head attention (separate, packed `[q|k|v]` and packed `[k|v]` projections): heads
//! read and written in place, the weights recomputed in the backward pass.

use super::*;

/// Multi-head scaled dot-product attention on `[b, t, dim]` activations, heads read and
/// written in place (no split / merge copies):
/// `out[.., h] = softmax(q_h k_h^T / sqrt(dim / heads) + bias) v_h` for each head `h`
/// (columns `h * hd .. (h + 1) * hd`), with a backward pass to `q`, `k` and `v` (the
/// attention weights are recomputed in the backward pass, not stored).
///
/// Shapes: `q: [b, tq, dim]`, `k: [b, tk, dim]`, `v: [b, tk, dim]`, `bias: [b, tk]` (additive,
/// see [`crate::ops::mask_to_bias`]) -> `[b, tq, dim]`.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, tq, d) = q.dims3()?;
    let (bk, tk, dk) = k.dims3()?;
    if heads == 0
        || d == 0
        || tk == 0
        || d % heads != 0
        || k.dims() != v.dims()
        || bk != b
        || dk != d
    {
        return Err(crate::error::NnError::Config(format!(
            "attention with {heads} heads got q {:?}, k {:?}, v {:?}",
            q.dims(),
            k.dims(),
            v.dims()
        )));
    }
    if let Some(m) = bias {
        if m.dims() != [b, tk] {
            return Err(crate::error::NnError::Config(format!(
                "attention bias must be [{b}, {tk}], got {:?}",
                m.dims()
            )));
        }
    }
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    let mut ts = vec![q, k, v];
    ts.extend(bias);
    if fused_ok(&ts) {
        let op = AttentionOp {
            heads,
            bias: bias.map(Tensor::contiguous).transpose()?,
        };
        return Ok(q
            .contiguous()?
            .apply_op3(&k.contiguous()?, &v.contiguous()?, op)?);
    }
    let split = |x: &Tensor, t: usize| -> Result<Tensor> {
        Ok(x.reshape((b, t, heads, d / heads))?
            .transpose(1, 2)?
            .contiguous()?)
    };
    let (qh, kh, vh) = (split(q, tq)?, split(k, tk)?, split(v, tk)?);
    let scores = qh.matmul(&kh.transpose(2, 3)?.contiguous()?)?;
    let attn = attention_softmax(&scores, scale, bias)?;
    let out = attn.matmul(&vh)?; // [b, h, tq, hd]
    Ok(out.transpose(1, 2)?.reshape((b, tq, d))?)
}

/// The f32 data of a contiguous CPU tensor's storage (a read guard from
/// [`Tensor::storage_and_layout`] kept alive by the caller).
pub(super) fn storage_slice<'a>(
    s: &'a candle_core::Storage,
    l: &Layout,
    op: &str,
) -> candle_core::Result<&'a [f32]> {
    let candle_core::Storage::Cpu(cpu) = s else {
        return Err(candle_core::Error::Msg(format!(
            "{op}: CPU tensor expected"
        )));
    };
    slice(cpu, l, op)
}

/// Self-attention on packed projections: `qkv = [q | k | v]` along the last dim (one matmul
/// for all three, see [`crate::MultiHeadAttention`]), same maths as [`attention`], with a
/// backward pass to `qkv`.
///
/// Shapes: `qkv: [b, t, 3 * dim]`, `bias: [b, t]` -> `[b, t, dim]`.
pub fn self_attention_packed(qkv: &Tensor, heads: usize, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, t, d3) = qkv.dims3()?;
    let d = d3 / 3;
    if d3 % 3 != 0 || d == 0 || t == 0 || heads == 0 || d % heads != 0 {
        return Err(crate::error::NnError::Config(format!(
            "packed self-attention with {heads} heads got qkv {:?}",
            qkv.dims()
        )));
    }
    check_bias(bias, b, t)?;
    let mut ts = vec![qkv];
    ts.extend(bias);
    if fused_ok(&ts) {
        let op = PackedAttentionOp {
            heads,
            bias: bias.map(Tensor::contiguous).transpose()?,
        };
        return Ok(qkv.contiguous()?.apply_op1(op)?);
    }
    let q = qkv.narrow(2, 0, d)?;
    let k = qkv.narrow(2, d, d)?;
    let v = qkv.narrow(2, 2 * d, d)?;
    attention(&q, &k, &v, heads, bias)
}

/// Cross-attention on packed key / value projections `kv = [k | v]`; see
/// [`self_attention_packed`].
///
/// Shapes: `q: [b, tq, dim]`, `kv: [b, tk, 2 * dim]`, `bias: [b, tk]` -> `[b, tq, dim]`.
pub fn cross_attention_packed(
    q: &Tensor,
    kv: &Tensor,
    heads: usize,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, _, d) = q.dims3()?;
    let (bk, tk, d2) = kv.dims3()?;
    if bk != b || d2 != 2 * d || d == 0 || tk == 0 || heads == 0 || d % heads != 0 {
        return Err(crate::error::NnError::Config(format!(
            "packed cross-attention with {heads} heads got q {:?}, kv {:?}",
            q.dims(),
            kv.dims()
        )));
    }
    check_bias(bias, b, tk)?;
    let mut ts = vec![q, kv];
    ts.extend(bias);
    if fused_ok(&ts) {
        let op = PackedAttentionOp {
            heads,
            bias: bias.map(Tensor::contiguous).transpose()?,
        };
        return Ok(q.contiguous()?.apply_op2(&kv.contiguous()?, op)?);
    }
    let k = kv.narrow(2, 0, d)?;
    let v = kv.narrow(2, d, d)?;
    attention(q, &k, &v, heads, bias)
}

pub(super) fn check_bias(bias: Option<&Tensor>, b: usize, tk: usize) -> Result<()> {
    match bias {
        Some(m) if m.dims() != [b, tk] => Err(crate::error::NnError::Config(format!(
            "attention bias must be [{b}, {tk}], got {:?}",
            m.dims()
        ))),
        _ => Ok(()),
    }
}

/// Where q, k and v of one attention call live: element `j` of head `h` of token `i` of batch
/// element `bi` is at `(bi * t + i) * rs + off + h * hd + j` of its slice (`t` = `tq` for q,
/// `tk` for k and v), so packed `[q | k | v]` projections are read without copies.
#[derive(Clone, Copy)]
pub(super) struct AttnGeom {
    b: usize,
    tq: usize,
    tk: usize,
    d: usize,
    hd: usize,
    heads: usize,
    scale: f32,
    q_rs: usize,
    q_off: usize,
    kv_rs: usize,
    k_off: usize,
    v_off: usize,
}

impl AttnGeom {
    pub(super) fn new(
        (b, tq, tk, d): (usize, usize, usize, usize),
        heads: usize,
        (q_rs, q_off): (usize, usize),
        (kv_rs, k_off, v_off): (usize, usize, usize),
    ) -> Self {
        let hd = d / heads.max(1);
        AttnGeom {
            b,
            tq,
            tk,
            d,
            hd,
            heads,
            scale: 1.0 / (hd.max(1) as f32).sqrt(),
            q_rs,
            q_off,
            kv_rs,
            k_off,
            v_off,
        }
    }

    fn q<'a>(&self, q: &'a [f32], bi: usize, h: usize) -> MatRef<'a> {
        let off = bi * self.tq * self.q_rs + self.q_off + h * self.hd;
        MatRef::rows(q, off, self.tq, self.hd, self.q_rs)
    }

    fn kv<'a>(&self, x: &'a [f32], col: usize, bi: usize, h: usize) -> MatRef<'a> {
        let off = bi * self.tk * self.kv_rs + col + h * self.hd;
        MatRef::rows(x, off, self.tk, self.hd, self.kv_rs)
    }

    /// `P = softmax(scale q_h k_h^T + bias)` of batch element `bi`, head `h`, into `p [tq * tk]`.
    fn probs(
        &self,
        p: &mut [f32],
        q: &[f32],
        k: &[f32],
        bias: Option<&[f32]>,
        bi: usize,
        h: usize,
    ) -> candle_core::Result<()> {
        let tk = self.tk;
        let kh = self.kv(k, self.k_off, bi, h);
        crate::gemm::matmul(p, 0, tk, false, self.q(q, bi, h), kh.t(), 1).map_err(msg)?;
        let brow = bias.map(|bv| &bv[bi * tk..(bi + 1) * tk]);
        super::simd::scaled_softmax_rows_in_place(p, tk, self.scale, brow);
        Ok(())
    }

    /// The attention output of batch element `bi` into `o [tq * d]` (row-major).
    fn forward_batch(
        &self,
        o: &mut [f32],
        (q, k, v): (&[f32], &[f32], &[f32]),
        bias: Option<&[f32]>,
        bi: usize,
    ) -> candle_core::Result<()> {
        let mut p = vec![0f32; self.tq * self.tk];
        for h in 0..self.heads {
            self.probs(&mut p, q, k, bias, bi, h)?;
            let pm = MatRef::rows(&p, 0, self.tq, self.tk, self.tk);
            let vh = self.kv(v, self.v_off, bi, h);
            crate::gemm::matmul(o, h * self.hd, self.d, false, pm, vh, 1).map_err(msg)?;
        }
        Ok(())
    }

    /// An error naming `what` unless `len` is the `[b, tq, d]` of the output.
    fn check_btd(&self, len: usize, what: &str) -> candle_core::Result<()> {
        if len == self.b * self.tq * self.d {
            return Ok(());
        }
        Err(candle_core::Error::Msg(format!(
            "{what} of {len} values for [{}, {}, {}]",
            self.b, self.tq, self.d
        )))
    }

    /// The whole output `[b, tq, d]`, batch elements in parallel.
    pub(super) fn forward(
        &self,
        qkv: (&[f32], &[f32], &[f32]),
        bias: Option<&[f32]>,
    ) -> candle_core::Result<Vec<f32>> {
        let mut out = vec![0f32; self.b * self.tq * self.d];
        self.forward_into(&mut out, qkv, bias)?;
        Ok(out)
    }

    /// [`AttnGeom::forward`] into `out [b * tq * d]`, every element of which it writes
    /// (each head's columns of every row), so `out` may hold anything before.
    pub(super) fn forward_into(
        &self,
        out: &mut [f32],
        qkv: (&[f32], &[f32], &[f32]),
        bias: Option<&[f32]>,
    ) -> candle_core::Result<()> {
        self.check_btd(out.len(), "attention output")?;
        out.par_chunks_mut((self.tq * self.d).max(1))
            .enumerate()
            .try_for_each(|(bi, o)| self.forward_batch(o, qkv, bias, bi))
    }

    /// Gradients `(dq [tq * d], dk [tk * d], dv [tk * d])` (row-major) of batch element `bi`
    /// from the incoming gradient `g [b, tq, d]`, the weights `P` recomputed:
    /// `dV = P^T dO`, `dP = dO V^T`, `dS = scale P (dP - rowsum(dP P))`, `dQ = dS K`,
    /// `dK = dS^T Q`.
    pub(super) fn backward_batch(
        &self,
        (q, k, v): (&[f32], &[f32], &[f32]),
        g: &[f32],
        bias: Option<&[f32]>,
        bi: usize,
    ) -> candle_core::Result<[Vec<f32>; 3]> {
        let AttnGeom { tq, tk, d, hd, .. } = *self;
        let mut dq = vec![0f32; tq * d];
        let mut dk = vec![0f32; tk * d];
        let mut dv = vec![0f32; tk * d];
        let mut p = vec![0f32; tq * tk];
        let mut dp = vec![0f32; tq * tk];
        for h in 0..self.heads {
            let go = MatRef::rows(g, bi * tq * d + h * hd, tq, hd, d);
            let (qh, kh, vh) = (
                self.q(q, bi, h),
                self.kv(k, self.k_off, bi, h),
                self.kv(v, self.v_off, bi, h),
            );
            self.probs(&mut p, q, k, bias, bi, h)?;
            let pm = MatRef::rows(&p, 0, tq, tk, tk);
            crate::gemm::matmul(&mut dv, h * hd, d, false, pm.t(), go, 1).map_err(msg)?;
            crate::gemm::matmul(&mut dp, 0, tk, false, go, vh.t(), 1).map_err(msg)?;
            for (drow, prow) in dp.chunks_mut(tk).zip(p.chunks(tk)) {
                let dot = dot_lanes(drow, prow);
                drow.iter_mut()
                    .zip(prow)
                    .for_each(|(dv, pv)| *dv = self.scale * pv * (*dv - dot));
            }
            let ds = MatRef::rows(&dp, 0, tq, tk, tk);
            crate::gemm::matmul(&mut dq, h * hd, d, false, ds, kh, 1).map_err(msg)?;
            crate::gemm::matmul(&mut dk, h * hd, d, false, ds.t(), qh, 1).map_err(msg)?;
        }
        Ok([dq, dk, dv])
    }

    /// [`AttnGeom::backward_batch`] for every batch element, in parallel.
    fn backward(
        &self,
        qkv: (&[f32], &[f32], &[f32]),
        g: &[f32],
        bias: Option<&[f32]>,
    ) -> candle_core::Result<Vec<[Vec<f32>; 3]>> {
        self.check_btd(g.len(), "valuerl-attention-bwd: grad")?;
        (0..self.b)
            .into_par_iter()
            .map(|bi| self.backward_batch(qkv, g, bias, bi))
            .collect()
    }
}

pub(super) fn msg(e: crate::error::NnError) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

/// Concatenates, for every batch element `bi`, the row-major blocks `per[bi][j]` (`rows x
/// width_j`) for `j` in `parts` column-wise into one `[b, rows, sum(width_j)]` tensor: the
/// gradient of q, k or v alone, or of packed `[q | k | v]` / `[k | v]` projections.
pub(super) fn interleave(
    per: &[[Vec<f32>; 3]],
    parts: &[usize],
    rows: usize,
    shape: Shape,
) -> candle_core::Result<Tensor> {
    let widths: Vec<usize> = parts
        .iter()
        .map(|&j| per.first().map_or(0, |p| p[j].len() / rows.max(1)))
        .collect();
    let width: usize = widths.iter().sum();
    let mut out = vec![0f32; per.len() * rows * width];
    out.par_chunks_mut((rows * width).max(1))
        .zip(per.par_iter())
        .for_each(|(o, grads)| interleave_rows(o, grads, parts, &widths));
    Tensor::from_vec(out, shape, &candle_core::Device::Cpu)
}

/// One batch element of [`interleave`]: row `i` of `o` (row length `sum(widths)`) becomes
/// the rows `i` of `grads[j]` (width `widths[k]` for `j = parts[k]`) side by side.
pub(super) fn interleave_rows(
    o: &mut [f32],
    grads: &[Vec<f32>; 3],
    parts: &[usize],
    widths: &[usize],
) {
    let width: usize = widths.iter().sum();
    for (i, orow) in o.chunks_mut(width.max(1)).enumerate() {
        let mut c = 0;
        for (&j, &w) in parts.iter().zip(widths) {
            orow[c..c + w].copy_from_slice(&grads[j][i * w..(i + 1) * w]);
            c += w;
        }
    }
}

/// [`attention`]: separate `q`, `k`, `v` tensors `[b, t, dim]`.
pub(super) struct AttentionOp {
    heads: usize,
    /// `[b, tk]` additive bias, contiguous.
    bias: Option<Tensor>,
}

impl AttentionOp {
    fn geom(&self, lq: &Layout, lk: &Layout) -> candle_core::Result<AttnGeom> {
        let (b, tq, d) = lq.shape().dims3()?;
        let (_, tk, _) = lk.shape().dims3()?;
        Ok(AttnGeom::new((b, tq, tk, d), self.heads, (d, 0), (d, 0, 0)))
    }
}

/// Runs `f` with the bias data, if any.
pub(super) fn with_bias<T>(
    bias: &Option<Tensor>,
    op: &str,
    f: impl FnOnce(Option<&[f32]>) -> candle_core::Result<T>,
) -> candle_core::Result<T> {
    match bias {
        Some(b) => {
            let (s, l) = b.storage_and_layout();
            f(Some(storage_slice(&s, l, op)?))
        }
        None => f(None),
    }
}

impl CustomOp3 for AttentionOp {
    fn name(&self) -> &'static str {
        "valuerl-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let qkv = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        let geom = self.geom(l1, l2)?;
        let out = with_bias(&self.bias, op, |bias| geom.forward(qkv, bias))?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = "valuerl-attention-bwd";
        let g = grad.contiguous()?;
        let (sq, lq) = q.storage_and_layout();
        let (sk, lk) = k.storage_and_layout();
        let (sv, lv) = v.storage_and_layout();
        let (sg, lg) = g.storage_and_layout();
        let data = (
            storage_slice(&sq, lq, op)?,
            storage_slice(&sk, lk, op)?,
            storage_slice(&sv, lv, op)?,
        );
        let geom = self.geom(lq, lk)?;
        let gd = storage_slice(&sg, lg, op)?;
        let per = with_bias(&self.bias, op, |bias| geom.backward(data, gd, bias))?;
        Ok((
            Some(interleave(&per, &[0], geom.tq, q.shape().clone())?),
            Some(interleave(&per, &[1], geom.tk, k.shape().clone())?),
            Some(interleave(&per, &[2], geom.tk, v.shape().clone())?),
        ))
    }
}

/// [`self_attention_packed`] (one input `[q | k | v]`) and [`cross_attention_packed`] (inputs
/// `q` and `[k | v]`).
pub(super) struct PackedAttentionOp {
    heads: usize,
    /// `[b, tk]` additive bias, contiguous.
    bias: Option<Tensor>,
}

impl PackedAttentionOp {
    fn self_geom(&self, l: &Layout) -> candle_core::Result<AttnGeom> {
        let (b, t, d3) = l.shape().dims3()?;
        let d = d3 / 3;
        Ok(AttnGeom::new(
            (b, t, t, d),
            self.heads,
            (d3, 0),
            (d3, d, 2 * d),
        ))
    }

    fn cross_geom(&self, lq: &Layout, lkv: &Layout) -> candle_core::Result<AttnGeom> {
        let (b, tq, d) = lq.shape().dims3()?;
        let (_, tk, d2) = lkv.shape().dims3()?;
        Ok(AttnGeom::new(
            (b, tq, tk, d),
            self.heads,
            (d, 0),
            (d2, 0, d),
        ))
    }
}

impl CustomOp1 for PackedAttentionOp {
    fn name(&self) -> &'static str {
        "valuerl-self-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let x = slice(s, l, op)?;
        let geom = self.self_geom(l)?;
        let out = with_bias(&self.bias, op, |bias| geom.forward((x, x, x), bias))?;
        Ok((CpuStorage::F32(out), Shape::from((geom.b, geom.tq, geom.d))))
    }

    fn bwd(
        &self,
        qkv: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let op = "valuerl-self-attention-bwd";
        let g = grad.contiguous()?;
        let (sx, lx) = qkv.storage_and_layout();
        let (sg, lg) = g.storage_and_layout();
        let x = storage_slice(&sx, lx, op)?;
        let geom = self.self_geom(lx)?;
        let gd = storage_slice(&sg, lg, op)?;
        let per = with_bias(&self.bias, op, |bias| geom.backward((x, x, x), gd, bias))?;
        Ok(Some(interleave(
            &per,
            &[0, 1, 2],
            geom.tq,
            qkv.shape().clone(),
        )?))
    }
}

impl CustomOp2 for PackedAttentionOp {
    fn name(&self) -> &'static str {
        "valuerl-cross-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let (q, kv) = (slice(s1, l1, op)?, slice(s2, l2, op)?);
        let geom = self.cross_geom(l1, l2)?;
        let out = with_bias(&self.bias, op, |bias| geom.forward((q, kv, kv), bias))?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        kv: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let op = "valuerl-cross-attention-bwd";
        let g = grad.contiguous()?;
        let (sq, lq) = q.storage_and_layout();
        let (skv, lkv) = kv.storage_and_layout();
        let (sg, lg) = g.storage_and_layout();
        let (qd, kvd) = (storage_slice(&sq, lq, op)?, storage_slice(&skv, lkv, op)?);
        let geom = self.cross_geom(lq, lkv)?;
        let gd = storage_slice(&sg, lg, op)?;
        let per = with_bias(&self.bias, op, |bias| {
            geom.backward((qd, kvd, kvd), gd, bias)
        })?;
        Ok((
            Some(interleave(&per, &[0], geom.tq, q.shape().clone())?),
            Some(interleave(&per, &[1, 2], geom.tk, kv.shape().clone())?),
        ))
    }
}
