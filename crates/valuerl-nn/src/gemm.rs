//! A bounds-checked, safe interface to the `gemm` crate (the matmul engine of candle's CPU
//! backend), for the fused kernels of [`crate::kernels`] that multiply strided sub-matrices
//! (one attention head inside a `[t, dim]` activation, a transposed weight) without copying
//! them out first.
//!
//! This is the only module of the workspace with `unsafe` code: `gemm::gemm` takes raw
//! pointers and strides. [`matmul`] checks, before the call, that every element the
//! product reads or writes lies inside the slices it was given, and the borrow checker
//! guarantees the output does not alias the inputs, which are exactly the preconditions of
//! `gemm::gemm`.

use crate::error::{NnError, Result};

/// A read-only strided `rows x cols` matrix inside `data`: element `(i, j)` is
/// `data[offset + i * row_stride + j * col_stride]`.
#[derive(Debug, Clone, Copy)]
pub struct MatRef<'a> {
    /// The backing storage.
    pub data: &'a [f32],
    /// Index of element `(0, 0)`.
    pub offset: usize,
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// Distance between rows.
    pub row_stride: usize,
    /// Distance between columns.
    pub col_stride: usize,
}

impl<'a> MatRef<'a> {
    /// A row-major `rows x cols` matrix starting at `offset` with rows `row_stride` apart.
    pub fn rows(
        data: &'a [f32],
        offset: usize,
        rows: usize,
        cols: usize,
        row_stride: usize,
    ) -> Self {
        MatRef {
            data,
            offset,
            rows,
            cols,
            row_stride,
            col_stride: 1,
        }
    }

    /// The transpose (a view: strides swapped).
    pub fn t(self) -> Self {
        MatRef {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }
}

/// Largest index a strided matrix touches, or `None` when it is empty.
fn last_index(offset: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> Option<usize> {
    if rows == 0 || cols == 0 {
        return None;
    }
    Some(offset + (rows - 1) * rs + (cols - 1) * cs)
}

fn check(
    what: &str,
    len: usize,
    offset: usize,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
) -> Result<()> {
    match last_index(offset, rows, cols, rs, cs) {
        Some(last) if last >= len => Err(NnError::Config(format!(
            "gemm: {what} of {rows}x{cols} (offset {offset}, strides {rs}, {cs}) overruns its {len} values"
        ))),
        _ => Ok(()),
    }
}

/// `dst = lhs * rhs` (or `dst += lhs * rhs` with `accumulate`) where `dst` is the row-major
/// `lhs.rows x rhs.cols` matrix at `dst_offset` with rows `dst_row_stride` apart.
/// `threads > 1` lets gemm split the product over the current rayon pool.
pub fn matmul(
    dst: &mut [f32],
    dst_offset: usize,
    dst_row_stride: usize,
    accumulate: bool,
    lhs: MatRef<'_>,
    rhs: MatRef<'_>,
    threads: usize,
) -> Result<()> {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    if rhs.rows != k {
        return Err(NnError::Config(format!(
            "gemm: {m}x{k} times {}x{n}",
            rhs.rows
        )));
    }
    check("output", dst.len(), dst_offset, m, n, dst_row_stride, 1)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[dst_offset + i * dst_row_stride..][..n].fill(0.0);
            }
        }
        return Ok(());
    }
    check(
        "lhs",
        lhs.data.len(),
        lhs.offset,
        m,
        k,
        lhs.row_stride,
        lhs.col_stride,
    )?;
    check(
        "rhs",
        rhs.data.len(),
        rhs.offset,
        k,
        n,
        rhs.row_stride,
        rhs.col_stride,
    )?;
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    let stride = |s: usize| -> Result<isize> {
        isize::try_from(s).map_err(|_| NnError::Config(format!("gemm: stride {s} too large")))
    };
    let (d_rs, l_rs, l_cs, r_rs, r_cs) = (
        stride(dst_row_stride)?,
        stride(lhs.row_stride)?,
        stride(lhs.col_stride)?,
        stride(rhs.row_stride)?,
        stride(rhs.col_stride)?,
    );
    let dst = &mut dst[dst_offset..];
    let (lp, rp) = (&lhs.data[lhs.offset..], &rhs.data[rhs.offset..]);
    // SAFETY: the checks above put every element `gemm` reads (lhs, rhs: offset + i * rs +
    // j * cs for i < rows, j < cols) and writes (dst likewise, column stride 1) inside the
    // slices, strides are non-negative and fit `isize`, and `dst` is a unique borrow, so it
    // aliases neither input.
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            d_rs,
            accumulate,
            lp.as_ptr(),
            l_cs,
            l_rs,
            rp.as_ptr(),
            r_cs,
            r_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &MatRef<'_>, b: &MatRef<'_>) -> Vec<f32> {
        let mut out = vec![0f32; a.rows * b.cols];
        for i in 0..a.rows {
            for j in 0..b.cols {
                let mut s = 0f32;
                for k in 0..a.cols {
                    s += a.data[a.offset + i * a.row_stride + k * a.col_stride]
                        * b.data[b.offset + k * b.row_stride + j * b.col_stride];
                }
                out[i * b.cols + j] = s;
            }
        }
        out
    }

    #[test]
    fn strided_products_match_naive_and_bounds_are_checked() {
        let data: Vec<f32> = (0..200).map(|i| ((i * 37) % 17) as f32 - 8.0).collect();
        // A 5x3 block inside rows of 10 at offset 2, times the transpose of a 4x3 block.
        let a = MatRef::rows(&data, 2, 5, 3, 10);
        let b = MatRef::rows(&data, 60, 4, 3, 7).t();
        for threads in [1, 2] {
            let mut out = vec![1f32; 20];
            matmul(&mut out, 0, 4, false, a, b, threads).unwrap();
            assert_eq!(out, naive(&a, &b));
            // Accumulating adds to what is there.
            matmul(&mut out, 0, 4, true, a, b, threads).unwrap();
            let twice: Vec<f32> = naive(&a, &b).iter().map(|v| 2.0 * v).collect();
            assert_eq!(out, twice);
        }
        let mut small = vec![0f32; 19];
        assert!(matmul(&mut small, 0, 4, false, a, b, 1).is_err());
        let over = MatRef::rows(&data, 195, 2, 3, 10);
        let mut out = vec![0f32; 8];
        assert!(matmul(&mut out, 0, 4, false, over, b, 1).is_err());
        assert!(matmul(&mut out, 0, 4, false, a, a, 1).is_err());
    }
}
