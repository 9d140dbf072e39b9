//! [`Diagnostics`]: what evaluation measures along a rollout beside the rubric — the closest a
//! hand came to a free grasp site, where it started, the first close of a gripper and where,
//! and (with a keypose oracle) the read-out's error against the training label at the
//! policy's own states. It watches the control loop ([`EpisodeWatcher`]); the robot's loop runs
//! without it. Only the oracle, when asked to ([`Diagnostics::give_oracle`]), changes what the
//! policy is given.

use joyra_model::action_space::ACTION_DIM;

use super::keypose_oracle::{KeyposeOracle, ReadoutError};
use crate::runtime::control::EpisodeWatcher;
use crate::runtime::episode::{GripperPhase, PolicyOutput};
use crate::sim::env::Env;
use crate::sim::robot::{ArmSide, Effector, GRIPPER_CLOSED_BELOW};

/// What the diagnostics found over one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeDiagnostics {
    /// The closest a hand came to a free grasp site over the episode, m
    /// ([`Env::nearest_grasp_site_m`], before every tick and after the last).
    pub closest_grasp_site_m: Option<f64>,
    /// The same before the first tick (the hand at rest): what holding still would score.
    pub start_grasp_site_m: Option<f64>,
    /// Grasps made (a hand closing on an object).
    pub grasps: usize,
    /// The first time the policy commanded a gripper to close (its opening action crossing
    /// below one half from open): the tick, and that hand's distance to the nearest free
    /// grasp site then, m. `None` when no gripper closed (or the embodiment has none). A
    /// policy that closes on the demonstrations' schedule rather than where its hand is shows
    /// here as a close far from any site.
    pub first_close: Option<(u64, Option<f64>)>,
    /// The pixel read-out's error against the keypose oracle over the episode's re-plans, when
    /// there is an oracle and the policy has a read-out.
    pub readout_error: Option<ReadoutError>,
}

/// Evaluation's watcher of one episode. See the module doc.
#[derive(Debug)]
pub struct Diagnostics {
    start: Option<f64>,
    closest: Option<f64>,
    first_close: FirstClose,
    oracle: Option<KeyposeOracle>,
    give_oracle: bool,
    readout_error: Option<ReadoutError>,
}

impl Diagnostics {
    /// Diagnostics of the episode `env` is about to run; `oracle`, the keypose oracle of its
    /// scene (evaluation's `--keypose-oracle measure|use`).
    pub fn new(env: &Env, oracle: Option<KeyposeOracle>) -> Diagnostics {
        Diagnostics {
            start: env.nearest_grasp_site_m(),
            closest: None,
            first_close: FirstClose::new(env),
            oracle,
            give_oracle: false,
            readout_error: None,
        }
    }

    /// Also hand the oracle's label to the policy in place of its read-out's prediction.
    pub fn give_oracle(mut self, give: bool) -> Diagnostics {
        self.give_oracle = give;
        self
    }

    /// What was found, with the world as the episode left it.
    pub fn finish(self, env: &Env) -> EpisodeDiagnostics {
        EpisodeDiagnostics {
            closest_grasp_site_m: self.closest,
            start_grasp_site_m: self.start,
            grasps: env.world.grasps(),
            first_close: self.first_close.first,
            readout_error: self.readout_error,
        }
    }
}

impl EpisodeWatcher for Diagnostics {
    fn before_tick(&mut self, env: &Env) {
        if let Some(d) = env.nearest_grasp_site_m() {
            self.closest = Some(self.closest.map_or(d, |c| c.min(d)));
        }
    }

    fn ended(&mut self, env: &Env) {
        self.before_tick(env);
    }

    fn keypose_for_policy(
        &mut self,
        state: &[f32; ACTION_DIM],
        grippers: &GripperPhase,
    ) -> Option<[f32; 6]> {
        let o = self.oracle.as_ref().filter(|_| self.give_oracle)?;
        Some(o.label(state, grippers))
    }

    fn planned(&mut self, state: &[f32; ACTION_DIM], grippers: &GripperPhase, out: &PolicyOutput) {
        if let (Some(o), Some(pred)) = (&self.oracle, &out.readout) {
            self.readout_error.get_or_insert_with(Default::default).add(
                pred,
                &o.label(state, grippers),
                &o.mask(),
            );
        }
    }

    fn executing(&mut self, env: &Env, tick: u64, action: &[f32; ACTION_DIM]) {
        self.first_close.observe(env, tick, action);
    }
}

/// Watches the commanded gripper openings for the first close ([`EpisodeDiagnostics::first_close`]):
/// an opening action crossing below [`GRIPPER_CLOSED_BELOW`] from at or above it, on each arm
/// of the robot that has a gripper (dexterous hands have none).
#[derive(Debug)]
struct FirstClose {
    /// Each gripper's arm, action index and last commanded opening (at first, the state's).
    grippers: Vec<(ArmSide, usize, f32)>,
    /// The tick of the first close and that hand's distance to the nearest free grasp site.
    first: Option<(u64, Option<f64>)>,
}

impl FirstClose {
    fn new(env: &Env) -> Self {
        let state = env.state();
        let grippers = env
            .robot
            .arms
            .iter()
            .filter(|a| matches!(a.effector, Effector::Gripper { .. }))
            .map(|a| {
                let i = a.side.gripper_index();
                (a.side, i, state[i])
            })
            .collect();
        FirstClose {
            grippers,
            first: None,
        }
    }

    /// `action` is about to be executed at `tick`, from the world `env` shows.
    fn observe(&mut self, env: &Env, tick: u64, action: &[f32; ACTION_DIM]) {
        let closed = |v: f32| f64::from(v) < GRIPPER_CLOSED_BELOW;
        for (side, i, last) in self.grippers.iter_mut() {
            if self.first.is_none() && !closed(*last) && closed(action[*i]) {
                self.first = Some((tick, env.grasp_site_m_of(*side)));
            }
            *last = action[*i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::env::EnvConfig;
    use crate::sim::tasks::{Setting, Task};
    use joyra_model::action_space::Embodiment;

    fn env(embodiment: Embodiment) -> Env {
        Env::new(EnvConfig::new(Task::Mouse, Setting::Easy, 3, embodiment)).expect("env")
    }

    #[test]
    fn the_first_close_is_the_first_opening_command_below_one_half() {
        let env = env(Embodiment::G1Gripper);
        let mut w = FirstClose::new(&env);
        let open = env.state();
        let mut closing = open;
        closing[ArmSide::Right.gripper_index()] = 0.6;
        w.observe(&env, 0, &open);
        w.observe(&env, 1, &closing);
        assert_eq!(w.first, None, "0.6 is still open");
        let mut closed = open;
        closed[ArmSide::Right.gripper_index()] = 0.1;
        w.observe(&env, 2, &closed);
        let d = env.grasp_site_m_of(ArmSide::Right).expect("a free mouse");
        assert!(d > 0.05, "the hand starts away from the mouse: {d}");
        assert_eq!(w.first, Some((2, Some(d))));
        // Later closes (the left hand, or the right again after opening) do not move it.
        let mut both = closed;
        both[ArmSide::Left.gripper_index()] = 0.0;
        w.observe(&env, 3, &open);
        w.observe(&env, 4, &both);
        assert_eq!(w.first, Some((2, Some(d))));
    }

    #[test]
    fn a_gripper_that_starts_closed_or_is_absent_never_closes() {
        let env = env(Embodiment::G1Gripper);
        let mut closed = env.state();
        closed[ArmSide::Right.gripper_index()] = 0.0;
        let mut w = FirstClose::new(&env);
        w.grippers.iter_mut().for_each(|g| g.2 = 0.0);
        w.observe(&env, 0, &closed);
        assert_eq!(w.first, None, "no crossing from open");
        // Dexterous hands realise no gripper dimension: whatever is there is not a close.
        let env = env_dexterous();
        let mut w = FirstClose::new(&env);
        assert!(w.grippers.is_empty());
        w.observe(&env, 0, &closed);
        assert_eq!(w.first, None);
    }

    fn env_dexterous() -> Env {
        env(Embodiment::G1Dexterous)
    }
}
