//! The product kernel of GP requests (docs/design.md#gp-request):
//!
//! ```text
//! k((s, c), (s', c')) = σ_p² · k_s(‖s − s'‖/ℓ_s) · k_c(‖f_c − f_c'‖/ℓ_c)
//! ```
//!
//! with the same radial profile for both factors: `rbf` exp(−r²/2) or `matern52`
//! (1 + √5 r + 5r²/3)·exp(−√5 r). No normalisation: k(x, x) = σ_p².

use amf_bridge::view::Kernel;

/// The radial profile of `kernel` at squared scaled distance `r2` = r² (≥ 0, possibly +inf).
pub fn profile(kernel: Kernel, r2: f64) -> f64 {
    match kernel {
        Kernel::Rbf => (-0.5 * r2).exp(),
        Kernel::Matern52 => {
            let a = (5.0 * r2).sqrt(); // √5 r
            if a.is_finite() {
                (1.0 + a + a * a / 3.0) * (-a).exp()
            } else {
                0.0
            }
        }
    }
}

/// Squared Euclidean distance of two f32 vectors, in f64 (no ‖a‖² + ‖b‖² − 2ab cancellation).
pub fn squared_distance(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = f64::from(x) - f64::from(y);
            d * d
        })
        .sum()
}

/// One factor of the product kernel: a profile and a lengthscale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Factor {
    /// The radial profile.
    pub kernel: Kernel,
    /// 1/ℓ².
    inv_l2: f64,
}

impl Factor {
    /// `lengthscale` must be finite and > 0 (validation checks it).
    pub fn new(kernel: Kernel, lengthscale: f64) -> Self {
        Self {
            kernel,
            inv_l2: 1.0 / (lengthscale * lengthscale),
        }
    }

    /// k(‖a − b‖/ℓ).
    pub fn eval(&self, a: &[f32], b: &[f32]) -> f64 {
        profile(self.kernel, squared_distance(a, b) * self.inv_l2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profiles_at_known_points() {
        assert_eq!(profile(Kernel::Rbf, 0.0), 1.0);
        assert_eq!(profile(Kernel::Matern52, 0.0), 1.0);
        assert!((profile(Kernel::Rbf, 1.0) - (-0.5f64).exp()).abs() < 1e-16);
        assert!((profile(Kernel::Rbf, 4.0) - (-2.0f64).exp()).abs() < 1e-16);
        // r = 1: (1 + √5 + 5/3)·e^{−√5}.
        let s5 = 5f64.sqrt();
        let want = (1.0 + s5 + 5.0 / 3.0) * (-s5).exp();
        assert!((profile(Kernel::Matern52, 1.0) - want).abs() < 1e-15);
        // r = 2: (1 + 2√5 + 20/3)·e^{−2√5}.
        let want = (1.0 + 2.0 * s5 + 20.0 / 3.0) * (-2.0 * s5).exp();
        assert!((profile(Kernel::Matern52, 4.0) - want).abs() < 1e-15);
        for k in Kernel::ALL {
            assert_eq!(profile(k, f64::INFINITY), 0.0);
            assert_eq!(profile(k, 1e300), 0.0);
            // Monotone decreasing in r.
            let values: Vec<f64> = (0..50).map(|i| profile(k, f64::from(i) * 0.3)).collect();
            assert!(values.windows(2).all(|w| w[1] < w[0]), "{k:?}");
        }
    }

    #[test]
    fn factor_scales_by_the_lengthscale() {
        let f = Factor::new(Kernel::Rbf, 2.0);
        // ‖(3, 4)‖ = 5, r = 2.5.
        let got = f.eval(&[0.0, 0.0], &[3.0, 4.0]);
        assert!((got - (-0.5f64 * 6.25).exp()).abs() < 1e-16);
        assert_eq!(f.eval(&[1.5, -2.0], &[1.5, -2.0]), 1.0);
    }

    #[test]
    fn kernel_matrices_are_positive_semidefinite() {
        // Quadratic forms of random vectors with the product kernel over random pairs.
        let mut state = 11u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for kernel in Kernel::ALL {
            let fs = Factor::new(kernel, 0.7);
            let fc = Factor::new(kernel, 0.6);
            let n = 30;
            let states: Vec<[f32; 3]> = (0..n)
                .map(|_| [next() as f32, next() as f32, next() as f32])
                .collect();
            let tasks: Vec<[f32; 2]> = (0..n).map(|_| [next() as f32, next() as f32]).collect();
            let k: Vec<f64> = (0..n * n)
                .map(|ij| {
                    let (i, j) = (ij / n, ij % n);
                    fs.eval(&states[i], &states[j]) * fc.eval(&tasks[i], &tasks[j])
                })
                .collect();
            for i in 0..n {
                for j in 0..n {
                    assert_eq!(k[i * n + j], k[j * n + i], "symmetric");
                }
            }
            for _ in 0..200 {
                let x: Vec<f64> = (0..n).map(|_| next()).collect();
                let q: f64 = (0..n * n).map(|ij| x[ij / n] * k[ij] * x[ij % n]).sum();
                assert!(q >= -1e-12, "{kernel:?}: xᵀKx = {q}");
            }
        }
    }
}
