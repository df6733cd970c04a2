//! The dense kernels of the stage factorisation: Cholesky factors of the stage blocks, their
//! triangular solves, and the block products of the recursion, each compiled for the
//! transcription's stage sizes.

/// Lower Cholesky factor of the dense row-major `n × n` block, in place (upper part unused),
/// with the reciprocals of its diagonal on the diagonal: every use of a pivot divides by it,
/// and the divisions were a third of the factorisation's time.
///
/// Column by column, two at a time: once rows j and j + 1 are final, the entries of every
/// row below in those columns are independent of each other, so their dot products overlap.
/// Row by row, each entry waited on the one before it, and the kernel ran at half the
/// solver's instructions per cycle. Every entry is the same sum in the same order as row by
/// row (pairs of columns share their loads, a row's last odd column alone).
#[inline(always)]
fn cholesky_sized(a: &mut [f64], n: usize) -> bool {
    let mut j = 0;
    while j < n {
        if !pivot(a, n, j) {
            return false;
        }
        if j + 1 == n {
            break;
        }
        let (above, rest) = a.split_at_mut((j + 1) * n);
        let other = &above[j * n..j * n + j + 1];
        let row = &mut rest[..n];
        let sum = row[j] - dot(&row[..j], &other[..j]);
        row[j] = sum * other[j];
        if !pivot(a, n, j + 1) {
            return false;
        }
        for i in j + 2..n {
            let (above, rest) = a.split_at_mut(i * n);
            let row = &mut rest[..n];
            let l0 = &above[j * n..j * n + j + 1];
            let l1 = &above[(j + 1) * n..(j + 1) * n + j + 2];
            let (s0, s1) = dot2(&row[..j], &l0[..j], &l1[..j]);
            let v0 = (row[j] - s0) * l0[j];
            row[j] = v0;
            row[j + 1] = (row[j + 1] - s1 - v0 * l1[j]) * l1[j + 1];
        }
        j += 2;
    }
    true
}

/// Row i's pivot, its entries left of the diagonal final: the reciprocal of its square
/// root, or false where Φ is not positive definite.
#[inline(always)]
fn pivot(a: &mut [f64], n: usize, i: usize) -> bool {
    let row = &mut a[i * n..i * n + i + 1];
    let sum = row[i] - dot(&row[..i], &row[..i]);
    if !(sum > 0.0 && sum.is_finite()) {
        return false;
    }
    row[i] = sum.sqrt().recip();
    true
}

/// `v ← L⁻¹ v` for the lower factor `l` of [`cholesky`] (row-major, leading dimension n),
/// where the first `from` entries of v are zero (and stay so).
#[inline(always)]
fn forward_sized(l: &[f64], n: usize, v: &mut [f64], from: usize) {
    for i in from..n {
        let row = &l[i * n..i * n + i + 1];
        v[i] = (v[i] - dot(&row[from..i], &v[from..i])) * row[i];
    }
}

/// `v ← L⁻ᵀ v`, by rows of L: once x_i is known, its terms leave the equations above it.
#[inline(always)]
fn backward_sized(l: &[f64], n: usize, v: &mut [f64]) {
    for i in (0..n).rev() {
        let row = &l[i * n..i * n + i + 1];
        let x = v[i] * row[i];
        v[i] = x;
        for (vk, lk) in v[..i].iter_mut().zip(&row[..i]) {
            *vk -= lk * x;
        }
    }
}

/// `X ← X L⁻ᵀ` for the `rows × n` row-major X whose first `from` columns are zero.
///
/// Column by column across all rows: the rows' substitutions are independent, so the column's
/// entries overlap where one row's entries waited on each other. Two rows at a time share the
/// factor's loads; each entry is the same sum, in the same order, as row by row.
#[inline(always)]
fn solve_rows_sized(l: &[f64], n: usize, x: &mut [f64], rows: usize, from: usize) {
    let x = &mut x[..rows * n];
    for i in from..n {
        let row = &l[i * n..i * n + i + 1];
        let mut pairs = x.chunks_exact_mut(2 * n);
        for pair in &mut pairs {
            let (x0, x1) = pair.split_at_mut(n);
            let (s0, s1) = dot2(&row[from..i], &x0[from..i], &x1[from..i]);
            x0[i] = (x0[i] - s0) * row[i];
            x1[i] = (x1[i] - s1) * row[i];
        }
        let last = pairs.into_remainder();
        if !last.is_empty() {
            last[i] = (last[i] - dot(&row[from..i], &last[from..i])) * row[i];
        }
    }
}

/// `T −= A Bᵀ` for row-major `A` (t_rows × inner) and `B` (cols × inner) whose first `from`
/// columns are zero, T having t_rows rows of `T.len() / t_rows` columns; only the lower
/// triangle when `lower`.
#[inline(always)]
fn subtract_products_sized(
    t: &mut [f64],
    t_rows: usize,
    (a, b): (&[f64], &[f64]),
    inner: usize,
    from: usize,
    lower: bool,
) {
    if t_rows == 0 || inner == 0 {
        return;
    }
    let cols = t.len() / t_rows;
    for i in 0..t_rows {
        let ai = &a[i * inner + from..(i + 1) * inner];
        let last = if lower { i + 1 } else { cols };
        for (j, tij) in t[i * cols..i * cols + last].iter_mut().enumerate() {
            *tij -= dot(ai, &b[j * inner + from..(j + 1) * inner]);
        }
    }
}

/// `$body` with `$n` (and `$from`) bound to constants where they are a Hermite–Simpson
/// stage's: a grid point's `s` variables (the first stage) or a midpoint and an end point,
/// `2s`, whose coupling to the next stage skips the midpoint (`from = s`). The registered
/// problems' `s` are 5 (cart-pole), 7 (quadcopter), 8 (planar quadrotor) and 16 (3-D
/// quadrotor); with the sizes constant the kernels' loops unroll (with only the quadcopter's
/// sizes constant, the planar quadrotor's whole solve ran 1.17 times the instructions).
macro_rules! stage_sized {
    ($n:expr, $from:expr, |$size:ident, $skip:ident| $body:expr) => {
        match ($n, $from) {
            (5, 0) => {
                let ($size, $skip) = (5, 0);
                $body
            }
            (7, 0) => {
                let ($size, $skip) = (7, 0);
                $body
            }
            (8, 0) => {
                let ($size, $skip) = (8, 0);
                $body
            }
            (10, 0) => {
                let ($size, $skip) = (10, 0);
                $body
            }
            (10, 5) => {
                let ($size, $skip) = (10, 5);
                $body
            }
            (14, 0) => {
                let ($size, $skip) = (14, 0);
                $body
            }
            (14, 7) => {
                let ($size, $skip) = (14, 7);
                $body
            }
            (16, 0) => {
                let ($size, $skip) = (16, 0);
                $body
            }
            (16, 8) => {
                let ($size, $skip) = (16, 8);
                $body
            }
            (32, 0) => {
                let ($size, $skip) = (32, 0);
                $body
            }
            (32, 16) => {
                let ($size, $skip) = (32, 16);
                $body
            }
            ($size, $skip) => $body,
        }
    };
}

pub(super) fn cholesky(a: &mut [f64], n: usize) -> bool {
    stage_sized!(n, 0, |n, _from| cholesky_sized(a, n))
}

pub(super) fn forward(l: &[f64], n: usize, v: &mut [f64], from: usize) {
    stage_sized!(n, from, |n, from| forward_sized(l, n, v, from))
}

pub(super) fn backward(l: &[f64], n: usize, v: &mut [f64]) {
    stage_sized!(n, 0, |n, _from| backward_sized(l, n, v))
}

pub(super) fn solve_rows(l: &[f64], n: usize, x: &mut [f64], rows: usize, from: usize) {
    stage_sized!(n, from, |n, from| solve_rows_sized(l, n, x, rows, from))
}

/// [`subtract_products_sized`]; `scratch` holds at least `(inner − from) × cols` entries.
pub(super) fn subtract_products(
    t: &mut [f64],
    t_rows: usize,
    (a, b): (&[f64], &[f64]),
    inner: usize,
    from: usize,
    lower: bool,
) {
    stage_sized!(inner, from, |inner, from| subtract_products_sized(
        t,
        t_rows,
        (a, b),
        inner,
        from,
        lower
    ))
}

/// `y −= A x` for row-major A (y.len() × cols) whose first `from` columns are zero (the
/// coupling's midpoint columns): their products would add only zeros ahead of the sums.
pub(super) fn multiply_subtract(y: &mut [f64], a: &[f64], x: &[f64], cols: usize, from: usize) {
    for (i, yi) in y.iter_mut().enumerate() {
        *yi -= a[i * cols + from..(i + 1) * cols]
            .iter()
            .zip(&x[from..])
            .map(|(a, x)| a * x)
            .sum::<f64>();
    }
}

/// `y −= Aᵀ x` for row-major A (x.len() × cols), cols = y.len(), whose first `from`
/// columns are zero: those entries of y would lose only zeros.
pub(super) fn transpose_multiply_subtract(
    y: &mut [f64],
    a: &[f64],
    x: &[f64],
    cols: usize,
    from: usize,
) {
    for (r, xr) in x.iter().enumerate() {
        for (yi, a) in y[from..]
            .iter_mut()
            .zip(&a[r * cols + from..(r + 1) * cols])
        {
            *yi -= a * xr;
        }
    }
}

/// `(a·b0, a·b1)` over the length of `a`, two partial sums each.
#[inline(always)]
fn dot2(a: &[f64], b0: &[f64], b1: &[f64]) -> (f64, f64) {
    let n = a.len();
    let (b0, b1) = (&b0[..n], &b1[..n]);
    let (mut s0, mut s1, mut t0, mut t1) = (0.0, 0.0, 0.0, 0.0);
    let mut k = 0;
    while k + 2 <= n {
        s0 += a[k] * b0[k];
        s1 += a[k] * b1[k];
        t0 += a[k + 1] * b0[k + 1];
        t1 += a[k + 1] * b1[k + 1];
        k += 2;
    }
    if k < n {
        s0 += a[k] * b0[k];
        s1 += a[k] * b1[k];
    }
    (s0 + t0, s1 + t1)
}

/// Four partial sums: the dense kernels' dot products are 7 to 14 long, and one running sum
/// serialises them on the adder's latency.
#[inline(always)]
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let mut s = [0.0; 4];
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            s[k] += x[k] * y[k];
        }
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sqp::qp::tests::uniform;
    use rand_chacha::ChaCha8Rng;
    use rand_core::SeedableRng;

    /// Entries in [-1, 1), drawn as the QP tests draw theirs.
    fn entries(len: usize, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| uniform(&mut rng, -1.0, 1.0)).collect()
    }

    /// M Mᵀ + n I, row-major: positive definite.
    fn positive_definite(n: usize, seed: u64) -> Vec<f64> {
        let m = entries(n * n, seed);
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] = (0..n).map(|k| m[i * n + k] * m[j * n + k]).sum::<f64>()
                    + if i == j { n as f64 } else { 0.0 };
            }
        }
        a
    }

    /// The textbook factor, row by row, with its true diagonal.
    fn reference_cholesky(a: &[f64], n: usize) -> Vec<f64> {
        let mut l = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..=i {
                let sum = a[i * n + j] - (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum::<f64>();
                l[i * n + j] = if i == j {
                    sum.sqrt()
                } else {
                    sum / l[j * n + j]
                };
            }
        }
        l
    }

    #[test]
    fn the_column_ordered_factor_and_row_solves_match_the_textbook_at_every_size() {
        for n in 1..=17 {
            let a = positive_definite(n, n as u64);
            let l = reference_cholesky(&a, n);
            let mut f = a.clone();
            assert!(cholesky(&mut f, n), "n = {n}: positive definite");
            for i in 0..n {
                for j in 0..=i {
                    let got = if i == j {
                        f[i * n + i].recip()
                    } else {
                        f[i * n + j]
                    };
                    assert!(
                        (got - l[i * n + j]).abs() <= 1e-12 * n as f64,
                        "n = {n}: L[{i}][{j}]"
                    );
                }
            }
            for rows in 1..=5 {
                for from in [0, n / 2] {
                    let mut x = entries(rows * n, (n * 31 + rows) as u64);
                    for r in 0..rows {
                        x[r * n..r * n + from].fill(0.0);
                    }
                    let b = x.clone();
                    solve_rows(&f, n, &mut x, rows, from);
                    // X Lᵀ gives back B.
                    for r in 0..rows {
                        for c in 0..n {
                            let back: f64 = (0..=c).map(|k| x[r * n + k] * l[c * n + k]).sum();
                            assert!(
                                (back - b[r * n + c]).abs() <= 1e-12,
                                "n = {n}, rows = {rows}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_block_that_is_not_positive_definite_is_refused_at_any_size() {
        for n in 1..=9 {
            let mut a = positive_definite(n, 7 + n as u64);
            // The last pivot negative: definiteness fails only at the end.
            a[n * n - 1] = -1.0;
            assert!(!cholesky(&mut a, n), "n = {n}");
        }
    }
}
