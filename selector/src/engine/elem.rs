//! The two element types of the cross-covariance products, f32 and f64, behind one trait.
//!
//! The dominant N·R·d products run in either precision with the same code; everything that
//! conditions the answer (the d×d or n_D×n_D factorisation, each block's m×m system, target
//! variances, the accumulation of gains) stays f64 (see [`super::cross`]).

use faer::MatRef;

use super::dense::ColMat;

/// f32 or f64.
pub(crate) trait Elem:
    faer::traits::RealField
    + Copy
    + Default
    + Send
    + Sync
    + std::fmt::Debug
    + std::ops::Mul<Output = Self>
    + std::ops::AddAssign
    + 'static
{
    /// f32 rows are read in place; f64 rows are converted into a buffer.
    const IS_F32: bool;

    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;

    /// Rows `start..start + n` of a row-major f32 matrix with `d` columns, as a `d × n`
    /// column-major view: the request's own memory for f32 (no copy), a conversion into `buf`
    /// for f64.
    fn rows<'x>(
        src: &'x [f32],
        d: usize,
        start: usize,
        n: usize,
        buf: &'x mut ColMat<Self>,
    ) -> MatRef<'x, Self>;
}

impl Elem for f32 {
    const IS_F32: bool = true;
    fn from_f64(x: f64) -> Self {
        x as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn rows<'x>(
        src: &'x [f32],
        d: usize,
        start: usize,
        n: usize,
        _buf: &'x mut ColMat<Self>,
    ) -> MatRef<'x, Self> {
        MatRef::from_column_major_slice(&src[start * d..(start + n) * d], d, n)
    }
}

impl Elem for f64 {
    const IS_F32: bool = false;
    fn from_f64(x: f64) -> Self {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
    fn rows<'x>(
        src: &'x [f32],
        d: usize,
        start: usize,
        n: usize,
        buf: &'x mut ColMat<Self>,
    ) -> MatRef<'x, Self> {
        for j in 0..n {
            let row = &src[(start + j) * d..(start + j + 1) * d];
            for (o, &x) in buf.col_mut(j).iter_mut().zip(row) {
                *o = f64::from(x);
            }
        }
        buf.first_cols(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_precisions_view_the_same_rows() {
        let src: Vec<f32> = (0..12).map(|x| x as f32).collect();
        let mut b32 = ColMat::<f32>::zeros(3, 2);
        let mut b64 = ColMat::<f64>::zeros(3, 2);
        let a = f32::rows(&src, 3, 1, 2, &mut b32);
        let b = f64::rows(&src, 3, 1, 2, &mut b64);
        for j in 0..2 {
            for i in 0..3 {
                assert_eq!(f64::from(a[(i, j)]), b[(i, j)]);
                assert_eq!(b[(i, j)], (3 * (1 + j) + i) as f64);
            }
        }
    }
}
