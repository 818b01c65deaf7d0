//! Adam's update of one parameter as one parallel pass (`tuning::adam`), with the roundings of
//! the candle-op formula it replaces, per element: candle's `affine(mul, add)` as
//! `v * mul + add` with `mul` and `add` in the element type, `sqr` as `v * v`, std's `sqrt`.
//! So the new parameter and moments are the formula's bit for bit, in one pass instead of a
//! dozen single-threaded ones with a temporary each.

use rayon::prelude::*;

use crate::kernels::elementwise::TASK_ELEMS;
use crate::kernels::float::CandleScalar;
use crate::kernels::simd::multiversion;

/// The step's constants, as candle's `affine` rounds them into the element type.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AdamStep<T> {
    /// `1 - beta1`.
    pub one_minus_b1: T,
    pub b2: T,
    /// `1 - beta2`.
    pub one_minus_b2: T,
    /// `1 / sqrt(1 - beta2^t)`.
    pub inv_bias2: T,
    pub eps: T,
    /// `lr / (1 - beta1^t)`.
    pub step_size: T,
    /// The L2 weight decay added to the gradient, if any.
    pub weight_decay: Option<T>,
}

impl<T: CandleScalar> AdamStep<T> {
    /// From the f64 values the formula passes to `affine`.
    pub(crate) fn new(
        (b1, b2): (f64, f64),
        (inv_bias2, eps, step_size): (f64, f64, f64),
        weight_decay: f64,
    ) -> Self {
        Self {
            one_minus_b1: T::from_f64(1.0 - b1),
            b2: T::from_f64(b2),
            one_minus_b2: T::from_f64(1.0 - b2),
            inv_bias2: T::from_f64(inv_bias2),
            eps: T::from_f64(eps),
            step_size: T::from_f64(step_size),
            weight_decay: (weight_decay != 0.0).then(|| T::from_f64(weight_decay)),
        }
    }
}

/// The updated `(theta, m, v)` from the parameter, its gradient and moments (one length).
pub(crate) fn update<T: CandleScalar>(
    theta: &[T],
    g: &[T],
    (m, v): (&[T], &[T]),
    k: AdamStep<T>,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let n = theta.len();
    assert!(
        g.len() == n && m.len() == n && v.len() == n,
        "adam: lengths"
    );
    let (mut theta2, mut m2, mut v2) = (vec![T::zero(); n], vec![T::zero(); n], vec![T::zero(); n]);
    theta2
        .par_chunks_mut(TASK_ELEMS)
        .zip(m2.par_chunks_mut(TASK_ELEMS))
        .zip(v2.par_chunks_mut(TASK_ELEMS))
        .enumerate()
        .for_each(|(i, ((t2, m2), v2))| {
            let r = i * TASK_ELEMS..(i * TASK_ELEMS + t2.len());
            let inputs = [&theta[r.clone()], &g[r.clone()], &m[r.clone()], &v[r]];
            update_chunk([t2, m2, v2], inputs, k);
        });
    (theta2, m2, v2)
}

multiversion! {
    #[simd(avx512, avx2)]
    /// One chunk of [`update`]: `out = [theta', m', v']`, `inputs = [theta, g, m, v]`.
    fn update_chunk<T: CandleScalar>(out: [&mut [T]; 3], inputs: [&[T]; 4], k: AdamStep<T>) {
        let zero = T::zero();
        let [t2, m2, v2] = out;
        let [theta, g, m, v] = inputs;
        for i in 0..t2.len() {
            let p = theta[i];
            // torch's L2 decay: g + wd * p (candle: `add(affine(p, wd, 0))`).
            let g = match k.weight_decay {
                Some(wd) => g[i] + (p * wd + zero),
                None => g[i],
            };
            // m + (g - m) (1 - b1); (b2 v) + (1 - b2) g^2.
            let m1 = m[i] + ((g - m[i]) * k.one_minus_b1 + zero);
            let v1 = (v[i] * k.b2 + zero) + ((g * g) * k.one_minus_b2 + zero);
            let denom = v1.candle_sqrt() * k.inv_bias2 + k.eps;
            t2[i] = p - ((m1 / denom) * k.step_size + zero);
            m2[i] = m1;
            v2[i] = v1;
        }
    }
}
