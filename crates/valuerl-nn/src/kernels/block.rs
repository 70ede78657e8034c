//! A whole pre-norm transformer block on plain buffers, inference only (`BlockInference`).

use super::*;

/// One pre-norm transformer block, `x + attn(ln1(x))` then `+ mlp(ln2(.))`, computed on plain
/// buffers in inference mode: five allocations per block instead of one per op, the residual
/// adds folded into the output projections (the product is accumulated onto `x + bias`) and
/// the GELU applied in place. Same maths as the layer-by-layer path (tested against it).
pub(crate) struct BlockInference<'a> {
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

impl BlockInference<'_> {
    /// Whether every tensor is f32 on the CPU (the only case this path handles).
    pub fn applies(&self, x: &Tensor, bias: Option<&Tensor>) -> bool {
        let mut ts = vec![
            x, self.ln1.0, self.ln1.1, self.qkv.0, self.qkv.1, self.out.0, self.out.1, self.ln2.0,
            self.ln2.1, self.fc1.0, self.fc1.1, self.fc2.0, self.fc2.1,
        ];
        ts.extend(bias);
        crate::mode::in_inference() && fused_ok(&ts)
    }

    /// Shapes: `x: [b, t, d]`, `bias: [b, t]` -> `[b, t, d]`.
    pub fn forward(&self, x: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let (h, _) = self.fc1.0.dims2()?;
        if self.heads == 0 || d == 0 || t == 0 || h == 0 || !d.is_multiple_of(self.heads) {
            return Err(crate::error::NnError::Config(format!(
                "transformer block with {} heads got {:?}",
                self.heads,
                x.dims()
            )));
        }
        check_bias(bias, b, t)?;
        let x = x.contiguous()?;
        let bias = bias.map(Tensor::contiguous).transpose()?;
        let op = "valuerl-block";
        fn guard(
            t: &Tensor,
        ) -> (
            std::sync::RwLockReadGuard<'_, candle_core::Storage>,
            &Layout,
        ) {
            t.storage_and_layout()
        }
        let g = [
            guard(&x),
            guard(self.ln1.0),
            guard(self.ln1.1),
            guard(self.qkv.0),
            guard(self.qkv.1),
            guard(self.out.0),
            guard(self.out.1),
            guard(self.ln2.0),
            guard(self.ln2.1),
            guard(self.fc1.0),
            guard(self.fc1.1),
            guard(self.fc2.0),
            guard(self.fc2.1),
        ];
        let mut v = Vec::with_capacity(g.len());
        for (s, l) in &g {
            v.push(storage_slice(s, l, op)?);
        }
        let bg = bias.as_ref().map(guard);
        let bv = match &bg {
            Some((s, l)) => Some(storage_slice(s, l, op)?),
            None => None,
        };
        let n = b * t;
        let threads = rayon::current_num_threads();
        let lin = |out: &mut Vec<f32>, inp: &[f32], w: &[f32], bias: &[f32], k: usize, m: usize| {
            // out (already holding the rows to accumulate onto) += bias + inp @ w^T
            out.par_chunks_mut(ROW_BLOCK * m).for_each(|blk| {
                blk.chunks_mut(m)
                    .for_each(|r| r.iter_mut().zip(bias).for_each(|(o, b)| *o += b))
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
        };
        let ln = |out: &mut [f32], inp: &[f32], w: &[f32], bb: &[f32], eps: f64| {
            layer_norm_rows(out, inp, w, bb, eps as f32)
        };
        let xs = v[0];
        // h = ln1(x)
        let mut hbuf = vec![0f32; n * d];
        ln(&mut hbuf, xs, v[1], v[2], self.ln1.2);
        // qkv = h Wqkv^T + bqkv
        let mut qkv = vec![0f32; n * 3 * d];
        lin(&mut qkv, &hbuf, v[3], v[4], d, 3 * d)?;
        // a = attention(qkv)
        let geom = AttnGeom::new((b, t, t, d), self.heads, (3 * d, 0), (3 * d, d, 2 * d));
        let a = geom
            .forward((&qkv, &qkv, &qkv), bv)
            .map_err(crate::error::NnError::from)?;
        drop(qkv);
        // x1 = x + a Wo^T + bo
        let mut x1 = xs.to_vec();
        lin(&mut x1, &a, v[5], v[6], d, d)?;
        drop(a);
        // h = ln2(x1); m = gelu(h W1^T + b1); out = x1 + m W2^T + b2
        ln(&mut hbuf, &x1, v[7], v[8], self.ln2.2);
        let mut hid = vec![0f32; n * h];
        lin(&mut hid, &hbuf, v[9], v[10], d, h)?;
        gelu_tanh_slice(&mut hid);
        lin(&mut x1, &hid, v[11], v[12], h, d)?;
        Ok(Tensor::from_vec(x1, (b, t, d), &candle_core::Device::Cpu)?)
    }
}
