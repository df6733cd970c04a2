//! Checks of an [`Nlp`]'s derivatives against central differences, for the tests of every
//! problem the solvers take.

use super::Nlp;

const STEP: f64 = 1e-6;

/// Assert that the gradient, the Jacobian (without duplicate entries) and the Lagrangian
/// Hessian `∇²(σ f + λᵀc)` of `nlp` at `z` match central differences, and that the Hessian
/// blocks fill only their declared nonzeros.
pub(crate) fn assert_derivatives(nlp: &dyn Nlp, z: &[f64], lambda: &[f64], sigma: f64) {
    let (n, m) = (nlp.num_variables(), nlp.num_constraints());
    let mut g = vec![0.0; n];
    nlp.gradient(z, &mut g);
    for i in 0..n {
        let (mut zp, mut zm) = (z.to_vec(), z.to_vec());
        zp[i] += STEP;
        zm[i] -= STEP;
        let fd = (nlp.objective(&zp) - nlp.objective(&zm)) / (2.0 * STEP);
        assert!(
            (fd - g[i]).abs() < 1e-6 * (1.0 + fd.abs()),
            "gradient, var {i}: {} vs {fd}",
            g[i]
        );
    }

    let pattern = nlp.jacobian_pattern();
    let mut values = vec![0.0; pattern.len()];
    nlp.jacobian_values(z, &mut values);
    let mut dense = vec![0.0; n * m];
    let mut seen = vec![false; n * m];
    for (&(r, c), v) in pattern.iter().zip(&values) {
        assert!(!seen[r * n + c], "duplicate Jacobian entry ({r},{c})");
        seen[r * n + c] = true;
        dense[r * n + c] = *v;
    }
    let (mut cp, mut cm) = (vec![0.0; m], vec![0.0; m]);
    for col in 0..n {
        let (mut zp, mut zm) = (z.to_vec(), z.to_vec());
        zp[col] += STEP;
        zm[col] -= STEP;
        nlp.constraints(&zp, &mut cp);
        nlp.constraints(&zm, &mut cm);
        for row in 0..m {
            let fd = (cp[row] - cm[row]) / (2.0 * STEP);
            let an = dense[row * n + col];
            assert!(
                (fd - an).abs() < 1e-6 * (1.0 + fd.abs()),
                "Jacobian ({row},{col}): {an} vs {fd}"
            );
        }
    }

    let layout = nlp.hessian_layout();
    let mut blocks: Vec<Vec<f64>> = layout
        .blocks
        .iter()
        .map(|b| vec![0.0; b.len() * b.len()])
        .collect();
    nlp.hessian_values(z, sigma, lambda, &mut blocks);
    let mut hessian = vec![0.0; n * n];
    for (b, (block, vars)) in blocks.iter().zip(&layout.blocks).enumerate() {
        let k = vars.len();
        for r in 0..k {
            for s in 0..k {
                if let Some(nonzeros) = &layout.nonzeros {
                    let declared = nonzeros[b].contains(&(r.min(s), r.max(s)));
                    assert!(
                        declared || block[r * k + s] == 0.0,
                        "Hessian block {b} ({r},{s}) is filled but not declared"
                    );
                }
                hessian[vars[r] * n + vars[s]] += block[r * k + s];
            }
        }
    }
    let grad_lagrangian = |z: &[f64]| -> Vec<f64> {
        let mut g = vec![0.0; n];
        nlp.gradient(z, &mut g);
        g.iter_mut().for_each(|v| *v *= sigma);
        let mut jv = vec![0.0; pattern.len()];
        nlp.jacobian_values(z, &mut jv);
        for (&(r, c), v) in pattern.iter().zip(&jv) {
            g[c] += v * lambda[r];
        }
        g
    };
    for col in 0..n {
        let (mut zp, mut zm) = (z.to_vec(), z.to_vec());
        zp[col] += STEP;
        zm[col] -= STEP;
        let (gp, gm) = (grad_lagrangian(&zp), grad_lagrangian(&zm));
        for row in 0..n {
            let fd = (gp[row] - gm[row]) / (2.0 * STEP);
            let an = hessian[row * n + col];
            assert!(
                (fd - an).abs() < 1e-5 * (1.0 + fd.abs()),
                "Hessian ({row},{col}): {an} vs {fd}"
            );
        }
    }
}
