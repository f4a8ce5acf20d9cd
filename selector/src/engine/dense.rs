//! Owned column-major f64 buffers, viewed as faer matrices.
//!
//! The engine keeps every embedding as a *column* (ψ(x) ∈ ℝ^d is column x), because the f32
//! request rows are already laid out that way: a row-major `n × d` block is a column-major
//! `d × n` block. The column stride is padded away from multiples of 256 elements, which
//! made faer's Cholesky up to 2× slower on these machines (notes/dependencies.md).

use faer::{MatMut, MatRef};

/// A `nrows × ncols` column-major matrix with column stride `ld ≥ nrows`.
#[derive(Debug, Clone)]
pub(crate) struct ColMat {
    data: Vec<f64>,
    nrows: usize,
    ncols: usize,
    ld: usize,
}

/// Column stride for `nrows` rows: a multiple of 8 (one AVX-512 register of f64) that is not a
/// multiple of 256, so that consecutive columns do not alias in the cache.
fn padded_ld(nrows: usize) -> usize {
    if nrows < 32 {
        return nrows.max(1);
    }
    let ld = nrows.next_multiple_of(8);
    if ld.trailing_zeros() >= 8 {
        ld + 8
    } else {
        ld
    }
}

impl ColMat {
    pub(crate) fn zeros(nrows: usize, ncols: usize) -> Self {
        let ld = padded_ld(nrows);
        Self {
            data: vec![0.0; ld * ncols],
            nrows,
            ncols,
            ld,
        }
    }

    pub(crate) fn identity(n: usize) -> Self {
        let mut m = Self::zeros(n, n);
        for i in 0..n {
            m.data[i * m.ld + i] = 1.0;
        }
        m
    }

    pub(crate) fn nrows(&self) -> usize {
        self.nrows
    }

    /// Column `j` (its `nrows` entries, without the padding).
    pub(crate) fn col(&self, j: usize) -> &[f64] {
        &self.data[j * self.ld..j * self.ld + self.nrows]
    }

    pub(crate) fn col_mut(&mut self, j: usize) -> &mut [f64] {
        &mut self.data[j * self.ld..j * self.ld + self.nrows]
    }

    pub(crate) fn as_ref(&self) -> MatRef<'_, f64> {
        self.first_cols(self.ncols)
    }

    pub(crate) fn as_mut(&mut self) -> MatMut<'_, f64> {
        self.first_cols_mut(self.ncols)
    }

    /// The leading `n ≤ ncols` columns (buffers sized for a full chunk serve a short last one).
    pub(crate) fn first_cols(&self, n: usize) -> MatRef<'_, f64> {
        MatRef::from_column_major_slice_with_stride(
            &self.data[..n * self.ld],
            self.nrows,
            n,
            self.ld,
        )
    }

    pub(crate) fn first_cols_mut(&mut self, n: usize) -> MatMut<'_, f64> {
        MatMut::from_column_major_slice_with_stride_mut(
            &mut self.data[..n * self.ld],
            self.nrows,
            n,
            self.ld,
        )
    }

    /// Copies the lower triangle onto the upper one (faer's triangular products and Cholesky
    /// only write the lower half).
    pub(crate) fn mirror_lower(&mut self) {
        let n = self.nrows.min(self.ncols);
        for j in 0..n {
            for i in j + 1..n {
                self.data[i * self.ld + j] = self.data[j * self.ld + i];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stride_avoids_multiples_of_256() {
        assert_eq!(padded_ld(0), 1);
        assert_eq!(padded_ld(17), 17);
        assert_eq!(padded_ld(64), 64);
        assert_eq!(padded_ld(1020), 1032);
        assert_eq!(padded_ld(1024), 1032);
        assert_eq!(padded_ld(1000), 1000);
    }

    #[test]
    fn views_respect_stride() {
        let mut m = ColMat::zeros(40, 3);
        m.col_mut(1)[2] = 5.0;
        assert_eq!(m.as_ref()[(2, 1)], 5.0);
        assert_eq!(m.first_cols(2).ncols(), 2);
        m.as_mut()[(3, 0)] = 7.0;
        m.mirror_lower();
        assert_eq!(m.col(0)[3], 7.0);
    }
}
