//! Dynamics written once, generically over num-dual's numbers: f64 for f (what the problems
//! evaluate), first-order vector duals (one pass, nx + nu directions) for the Jacobian and
//! second-order vector duals (one pass) for the ψ-contracted Hessian.
//!
//! The problems' own derivatives are hand-written, because these passes cost 2-700 times as
//! much (docs/TUNING.md, "Issue 25: problem derivatives"); the duals are the tests' exact
//! reference for them, far tighter than finite differences. The const dimensions stay inside
//! the problem modules; the [`super::Problem`] trait sees slices.

#[cfg(test)]
use nalgebra::{Const, U1};
use num_dual::DualNum;
#[cfg(test)]
use num_dual::{Dual2SVec64, DualSVec64};

/// A scalar the dynamics can be evaluated in: f64 or one of num-dual's duals over f64.
pub(super) trait Scalar: DualNum<Primitive = f64> + Copy {}

impl<D: DualNum<Primitive = f64> + Copy> Scalar for D {}

/// `ẋ = f(v)` with `v = [x, u]` stacked: NX states, N = NX + NU variables.
pub(super) trait Dynamics<const NX: usize, const N: usize> {
    fn rhs<D: Scalar>(&self, v: &[D; N]) -> [D; NX];
}

fn stack<const N: usize>(x: &[f64], u: &[f64]) -> [f64; N] {
    assert_eq!(
        x.len() + u.len(),
        N,
        "x and u do not have the problem's dimensions"
    );
    let mut v = [0.0; N];
    v[..x.len()].copy_from_slice(x);
    v[x.len()..].copy_from_slice(u);
    v
}

pub(super) fn value<S: Dynamics<NX, N>, const NX: usize, const N: usize>(
    s: &S,
    x: &[f64],
    u: &[f64],
    out: &mut [f64],
) {
    out.copy_from_slice(&s.rhs(&stack::<N>(x, u)));
}

/// `out = ∂f/∂v`, NX × N row-major.
#[cfg(test)]
pub(super) fn jacobian<S: Dynamics<NX, N>, const NX: usize, const N: usize>(
    s: &S,
    x: &[f64],
    u: &[f64],
    out: &mut [f64],
) {
    let v = stack::<N>(x, u);
    let seeded: [DualSVec64<N>; N] =
        std::array::from_fn(|i| DualSVec64::from_re(v[i]).derivative(i));
    for (r, fr) in s.rhs(&seeded).iter().enumerate() {
        // A row that no variable reaches (a constant) has no derivative part: zeros.
        let row = fr.eps.unwrap_generic(Const::<N>, U1);
        out[r * N..(r + 1) * N].copy_from_slice(row.as_slice());
    }
}

/// `out = ∇²(ψᵀ f)`, N × N row-major: each output's Hessian from one second-order pass,
/// summed with its multiplier.
#[cfg(test)]
pub(super) fn contracted_hessian<S: Dynamics<NX, N>, const NX: usize, const N: usize>(
    s: &S,
    x: &[f64],
    u: &[f64],
    psi: &[f64],
    out: &mut [f64],
) {
    let v = stack::<N>(x, u);
    let seeded: [Dual2SVec64<N>; N] =
        std::array::from_fn(|i| Dual2SVec64::from_re(v[i]).derivative(i));
    out.fill(0.0);
    for (fr, &w) in s.rhs(&seeded).iter().zip(psi) {
        let h = fr.v2.unwrap_generic(Const::<N>, Const::<N>);
        // Symmetric, so column-major storage reads as row-major.
        for (o, h) in out.iter_mut().zip(h.as_slice()) {
            *o += w * h;
        }
    }
}
