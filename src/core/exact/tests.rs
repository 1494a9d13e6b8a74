use super::*;
use crate::core::dynamics::{HeldFlow, Rk4};
use crate::core::game::{AffineGame, Game};

fn games() -> Vec<AffineGame> {
    let quad = AffineGame::quadratic(
        vec![2, 1, 2],
        vec![
            vec![3.0, 0.8, 0.2, 0.0, -0.1],
            vec![0.8, 2.0, -0.1, 0.3, 0.0],
            vec![0.3, 0.1, 4.0, 0.2, 0.1],
            vec![0.0, 0.2, 0.1, 2.5, -0.9],
            vec![0.1, 0.0, 0.3, -0.9, 1.5],
        ],
        vec![1.0, -2.0, 0.5, 0.3, -0.7],
    )
    .unwrap();
    let cournot = AffineGame::cournot(4, 10.0, 0.5, vec![1.0, 2.0, 1.5, 0.5]).unwrap();
    let energy =
        AffineGame::energy(vec![0.9, 0.8, 0.7], vec![vec![9.0, 11.0], vec![13.0, 15.0], vec![17.0, 19.0]], 0.05, vec![10.0, 12.0]).unwrap();
    vec![quad, cournot, energy]
}

/// A drive and a start that move every component.
fn start(n: usize) -> (Vec<f64>, Vec<f64>) {
    ((0..n).map(|k| (k as f64 * 0.9).sin() * 3.0).collect(), (0..n).map(|k| (k as f64 * 1.7).cos() * 0.8).collect())
}

#[test]
fn the_exact_step_is_what_a_fine_rk4_converges_to() {
    for g in games() {
        let (x0, drive) = start(g.dim());
        for i in 0..g.players() {
            let (off, ni) = (g.offset(i), g.blocks()[i]);
            let mut exact = x0.clone();
            ExactStep::new(g.as_affine().unwrap(), i, off, ni, 0.7).unwrap().step(g.as_affine().unwrap(), &drive, &mut exact, 0.4);
            let mut fine = x0.clone();
            let flow = HeldFlow { game: &g, player: i, epsilon: 0.7, drive: &drive };
            Rk4::new(g.dim()).player(&flow, &mut fine, 0.4, 4000);
            for (a, b) in exact.iter().zip(&fine) {
                assert!((a - b).abs() < 1e-12 * (1.0 + b.abs()), "{} player {i}: {a} against {b}", g.kind());
            }
        }
    }
}

#[test]
fn two_half_steps_are_one_whole_step() {
    for g in games() {
        let (x0, drive) = start(g.dim());
        let a = g.as_affine().unwrap();
        for i in 0..g.players() {
            let mut step = ExactStep::new(a, i, g.offset(i), g.blocks()[i], 1.3).unwrap();
            let (mut whole, mut halves) = (x0.clone(), x0.clone());
            step.step(a, &drive, &mut whole, 2.0);
            step.step(a, &drive, &mut halves, 1.0);
            step.step(a, &drive, &mut halves, 1.0);
            for (u, v) in whole.iter().zip(&halves) {
                assert!((u - v).abs() < 1e-13 * (1.0 + v.abs()), "{} player {i}: {u} against {v}", g.kind());
            }
        }
    }
}

#[test]
fn jacobi_stops_once_the_off_diagonal_is_round_off() {
    // Cyclic Jacobi converges quadratically: a dozen sweeps for any small matrix, where a test
    // of both triangles never stopped before the 100th.
    let mut rng = crate::core::rng::SplitMix64::new(7);
    for n in [2, 5, 12] {
        let mut a = vec![0.0; n * n];
        for r in 0..n {
            for c in 0..=r {
                let v = 2.0 * rng.next_f64() - 1.0 + if r == c { n as f64 } else { 0.0 };
                (a[r * n + c], a[c * n + r]) = (v, v);
            }
        }
        let (_, _, sweeps) = jacobi_sweeps(a, n);
        assert!(sweeps <= 12, "n = {n}: {sweeps} sweeps");
    }
}

#[test]
fn jacobi_diagonalises_a_symmetric_matrix() {
    let a = vec![4.0, 1.0, -2.0, 1.0, 3.0, 0.5, -2.0, 0.5, 1.0];
    let (l, q) = jacobi(a.clone(), 3);
    for r in 0..3 {
        for c in 0..3 {
            let back: f64 = (0..3).map(|k| q[r * 3 + k] * l[k] * q[c * 3 + k]).sum();
            let ortho: f64 = (0..3).map(|k| q[k * 3 + r] * q[k * 3 + c]).sum();
            assert!((back - a[r * 3 + c]).abs() < 1e-14, "Q L Q^T [{r}][{c}] = {back}");
            assert!((ortho - if r == c { 1.0 } else { 0.0 }).abs() < 1e-14);
        }
    }
}

#[test]
fn the_series_and_the_closed_form_meet_at_the_switch() {
    for z in [-1.0 + 1e-12, -1.0 - 1e-12, -0.999, -1.001] {
        let [e, p1, p2] = terms(z, 1.0);
        let em1 = libm::expm1(z);
        assert!((e - libm::exp(z)).abs() < 1e-16);
        assert!((p1 - em1 / z).abs() < 1e-15, "{z}");
        assert!((p2 - (em1 - z) / (z * z)).abs() < 1e-14, "{z}");
    }
    assert_eq!(terms(0.0, 2.0), [1.0, 2.0, 2.0]);
}

#[test]
fn an_asymmetric_own_block_is_refused() {
    #[derive(Debug)]
    struct Skew;
    impl Affine for Skew {
        fn own_block(&self, _: usize) -> Vec<f64> {
            vec![1.0, 0.5, 0.0, 1.0]
        }
        fn own_offset(&self, _: usize) -> Vec<f64> {
            vec![0.0; 2]
        }
        fn coupling(&self, _: usize, _: &[f64], out: &mut [f64]) {
            out.fill(0.0);
        }
        fn dense(&self) -> (nalgebra::DMatrix<f64>, nalgebra::DVector<f64>) {
            unimplemented!("not needed here")
        }
    }
    assert_eq!(ExactStep::new(&Skew, 0, 0, 2, 1.0).unwrap_err(), ExactError::NotSymmetric { player: 0 });
}
