//! Differential inverse kinematics as a quadratic programme solved by clarabel.
//!
//! Each QP step finds the joint increment `dq` that minimises
//! `‖W (J dq − v)‖² + λ‖dq‖² + μ‖q + dq − q_rest‖²` subject to the joint position limits
//! (`lower ≤ q + dq ≤ upper`) and the velocity limits over one control tick
//! (`|dq_total| ≤ v_max · dt`), where `v` is the clipped pose error toward the commanded
//! end-effector pose, `λ` the damping and `μ` a weak pull toward a rest posture that keeps
//! the redundant seventh degree of freedom away from the limits. A tick runs a few such steps.
//! The QP is written for clarabel as `P` upper triangle (CSC), `A x + s = b`, `s ≥ 0`.
//!
//! A solver failure is an [`IkError`] that the caller sees; a NaN joint is never returned.
//! This module must not know about the world or the tasks.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
};
use nalgebra::{DMatrix, DVector, Isometry3};

use super::kinematics::{jacobian_from_poses, pose_error, Chain};

/// Why an IK step failed.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum IkError {
    /// The configuration handed in does not fit the chain or holds a non-finite value.
    #[error(
        "IK for chain `{chain}`: joint vector of length {got} (want {want}) or non-finite entry"
    )]
    BadConfiguration {
        /// The chain's first joint name.
        chain: String,
        /// Length handed in.
        got: usize,
        /// The chain's degrees of freedom.
        want: usize,
    },
    /// The commanded pose holds a non-finite value.
    #[error("IK for chain `{chain}`: the commanded pose is not finite")]
    BadTarget {
        /// The chain's first joint name.
        chain: String,
    },
    /// clarabel could not be set up (bad settings or data).
    #[error("IK for chain `{chain}`: clarabel refused the problem: {message}")]
    Setup {
        /// The chain's first joint name.
        chain: String,
        /// clarabel's message.
        message: String,
    },
    /// clarabel ran but did not reach a solution.
    #[error("IK for chain `{chain}`: clarabel stopped with status {status} at QP step {step}")]
    NotSolved {
        /// The chain's first joint name.
        chain: String,
        /// clarabel's status, as text.
        status: String,
        /// Which QP step of the tick failed.
        step: usize,
    },
}

/// Weights and limits of the differential-IK QP.
#[derive(Debug, Clone, PartialEq)]
pub struct IkConfig {
    /// Control period (s); the velocity limits bound the joint change over one period.
    pub dt_s: f64,
    /// QP steps per control tick (the pose error is re-linearised between steps).
    pub steps_per_tick: usize,
    /// Damping `λ` on `‖dq‖²`.
    pub damping: f64,
    /// Weight `μ` of the pull toward the rest posture.
    pub rest_weight: f64,
    /// Weight of the rotation rows relative to translation (m per rad).
    pub rotation_weight: f64,
    /// Largest translation correction asked of one QP step (m).
    pub max_step_m: f64,
    /// Largest rotation correction asked of one QP step (rad).
    pub max_step_rad: f64,
}

impl Default for IkConfig {
    fn default() -> Self {
        IkConfig {
            dt_s: 1.0 / super::CONTROL_HZ,
            steps_per_tick: 3,
            damping: 1e-4,
            rest_weight: 1e-5,
            rotation_weight: 0.3,
            max_step_m: 0.05,
            max_step_rad: 0.5,
        }
    }
}

/// Advance `q` toward the joint configuration whose tool pose is `target`, for one control
/// tick: [`IkConfig::steps_per_tick`] QP steps, never leaving the joint position limits and
/// never moving a joint faster than its velocity limit. Returns the new configuration.
pub fn ik_tick(
    chain: &Chain,
    q: &[f64],
    target: &Isometry3<f64>,
    q_rest: &[f64],
    config: &IkConfig,
) -> Result<Vec<f64>, IkError> {
    let n = chain.dof();
    let name = chain
        .joints
        .first()
        .map(|j| j.name.clone())
        .unwrap_or_default();
    if q.len() != n || q_rest.len() != n || q.iter().chain(q_rest).any(|v| !v.is_finite()) {
        return Err(IkError::BadConfiguration {
            chain: name,
            got: q.len(),
            want: n,
        });
    }
    let target_finite = target.translation.vector.iter().all(|v| v.is_finite())
        && target.rotation.coords.iter().all(|v| v.is_finite());
    if !target_finite {
        return Err(IkError::BadTarget { chain: name });
    }
    let mut q_now: Vec<f64> = q.to_vec();
    chain.clamp(&mut q_now);
    let mut dq_total = vec![0.0; n];
    for step in 0..config.steps_per_tick.max(1) {
        let poses = chain.poses(&q_now);
        let mut err = pose_error(&poses.world_from_tool, target);
        // Clip the requested correction so the linearisation stays valid.
        let lin = err.fixed_rows::<3>(0).norm();
        if lin > config.max_step_m {
            let s = config.max_step_m / lin;
            err.fixed_rows_mut::<3>(0).scale_mut(s);
        }
        let ang = err.fixed_rows::<3>(3).norm();
        if ang > config.max_step_rad {
            let s = config.max_step_rad / ang;
            err.fixed_rows_mut::<3>(3).scale_mut(s);
        }
        if lin < 1e-7 && ang < 1e-7 {
            break;
        }
        let jac = jacobian_from_poses(chain, &poses);
        let mut w = DMatrix::<f64>::zeros(6, n);
        let mut v = DVector::<f64>::zeros(6);
        for r in 0..6 {
            let weight = if r < 3 { 1.0 } else { config.rotation_weight };
            for c in 0..n {
                w[(r, c)] = jac[(r, c)] * weight;
            }
            v[r] = err[r] * weight;
        }
        // Objective ½ dqᵀ P dq + cᵀ dq with P = 2(WᵀW + (λ+μ) I), c = −2(Wᵀv + μ(q_rest − q)).
        let mut p = w.transpose() * &w;
        for i in 0..n {
            p[(i, i)] += config.damping + config.rest_weight;
        }
        let wv = w.transpose() * &v;
        let mut c = vec![0.0; n];
        for i in 0..n {
            c[i] = -2.0 * (wv[i] + config.rest_weight * (q_rest[i] - q_now[i]));
        }
        let p2 = p * 2.0;
        // Box constraints: lb ≤ dq ≤ ub as [I; −I] dq + s = [ub; −lb], s ≥ 0.
        let mut b = vec![0.0; 2 * n];
        for (i, joint) in chain.joints.iter().enumerate() {
            let vmax = joint.max_velocity_rad_s * config.dt_s;
            let ub = (vmax - dq_total[i])
                .min(joint.upper_rad - q_now[i])
                .max(0.0);
            let lb = (-vmax - dq_total[i])
                .max(joint.lower_rad - q_now[i])
                .min(0.0);
            // A box of zero width has no interior for the solver: keep a sliver and clamp after.
            b[i] = ub.max(1e-9);
            b[n + i] = (-lb).max(1e-9);
        }
        let dq = solve_box_qp(&p2, &c, &b, n).map_err(|e| match e {
            QpFailure::Setup(message) => IkError::Setup {
                chain: name.clone(),
                message,
            },
            QpFailure::Status(status) => IkError::NotSolved {
                chain: name.clone(),
                status,
                step,
            },
        })?;
        for i in 0..n {
            let d = dq[i].clamp(-b[n + i], b[i]);
            q_now[i] += d;
            dq_total[i] += d;
        }
        chain.clamp(&mut q_now);
    }
    Ok(q_now)
}

/// Solve to convergence (many ticks) — for tests and for finding start postures: runs up to
/// `max_ticks` ticks and returns the configuration and the final (translation m, rotation rad)
/// error.
pub fn solve_pose(
    chain: &Chain,
    q_start: &[f64],
    target: &Isometry3<f64>,
    q_rest: &[f64],
    config: &IkConfig,
    max_ticks: usize,
) -> Result<(Vec<f64>, f64, f64), IkError> {
    let mut q = q_start.to_vec();
    let mut dist = super::kinematics::pose_distance(&chain.forward(&q), target);
    for _ in 0..max_ticks {
        if dist.0 < 1e-4 && dist.1 < 1e-3 {
            break;
        }
        q = ik_tick(chain, &q, target, q_rest, config)?;
        dist = super::kinematics::pose_distance(&chain.forward(&q), target);
    }
    Ok((q, dist.0, dist.1))
}

enum QpFailure {
    Setup(String),
    Status(String),
}

/// Solve `min ½ xᵀ P x + cᵀ x` s.t. `[I; −I] x + s = b`, `s ≥ 0` with clarabel.
fn solve_box_qp(p: &DMatrix<f64>, c: &[f64], b: &[f64], n: usize) -> Result<Vec<f64>, QpFailure> {
    // P: dense upper triangle, column by column.
    let mut colptr = Vec::with_capacity(n + 1);
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    colptr.push(0);
    for col in 0..n {
        for row in 0..=col {
            rowval.push(row);
            nzval.push(p[(row, col)]);
        }
        colptr.push(rowval.len());
    }
    let p_csc = CscMatrix::new(n, n, colptr, rowval, nzval);
    // A = [I; −I]: column j has +1 at row j and −1 at row n + j.
    let mut a_colptr = Vec::with_capacity(n + 1);
    let mut a_row = Vec::with_capacity(2 * n);
    let mut a_val = Vec::with_capacity(2 * n);
    a_colptr.push(0);
    for j in 0..n {
        a_row.push(j);
        a_val.push(1.0);
        a_row.push(n + j);
        a_val.push(-1.0);
        a_colptr.push(a_row.len());
    }
    let a_csc = CscMatrix::new(2 * n, n, a_colptr, a_row, a_val);
    let cones = [NonnegativeConeT(2 * n)];
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(100)
        .build()
        .map_err(|e| QpFailure::Setup(e.to_string()))?;
    let mut solver = DefaultSolver::new(&p_csc, c, &a_csc, b, &cones, settings)
        .map_err(|e| QpFailure::Setup(format!("{e:?}")))?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {}
        other => return Err(QpFailure::Status(format!("{other:?}"))),
    }
    let x = solver.solution.x.clone();
    if x.len() != n || x.iter().any(|v| !v.is_finite()) {
        return Err(QpFailure::Status("non-finite solution".to_string()));
    }
    Ok(x)
}
