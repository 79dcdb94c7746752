//! N environments of one robot stepped together (envpool-style): in parallel on the
//! rayon pool, writing observations and step results into preallocated flat buffers.
//!
//! Environment `i` is seeded `seed + i`; each owns its RNG, so results do not depend on
//! how many threads step the batch. Nothing allocates inside [`Batch::step`].
//!
//! Every environment carries a Raibert controller (SPEC §8), restarted whenever its
//! environment resets, so [`Batch::step_baseline`] can hand any subset of the batch to the
//! baseline policy, or add the caller's action to it (residual mode).

use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::ValidConfig;
use crate::control::{Raibert, RaibertParams};
use crate::error::{Error, Result};
use crate::lane::LanePath;
use crate::robot::{Drive, RobotLanes, RobotParams, RobotState};
use crate::task::{Command, Env, Progress, StepOutcome, check_command, observation_len};

/// What happens to an environment whose episode ended (gymnasium's three modes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AutoresetMode {
    /// The step after the end resets it (its action is ignored; reward 0, flags false).
    #[default]
    NextStep,
    /// The ending step resets it: the final observation goes to `final_observations`.
    SameStep,
    /// It stays ended until reset explicitly; stepping it is an error.
    Disabled,
}

/// A batch of `n` environments of the robot with `N` coordinates and `L` legs.
#[derive(Clone, Debug)]
pub struct Batch<const N: usize, const L: usize> {
    envs: Vec<Env<N, L>>,
    /// One baseline controller per environment.
    controllers: Vec<Raibert<L>>,
    autoreset: AutoresetMode,
    /// Flat `[n, obs_len]` observations.
    observations: Vec<f32>,
    /// Flat `[n, obs_len]` final observations of envs that ended this step (same-step mode).
    final_observations: Vec<f32>,
    outcomes: Vec<StepOutcome<L>>,
    /// Per env: it was reset inside the last step (next-step or same-step autoreset).
    autoreset_now: Vec<bool>,
    /// Flat `[n, 2L]` normalised actions applied in the last step.
    applied_actions: Vec<f32>,
    /// Per env: its state before the last call that changed it, until the next such call
    /// (see [`Batch::rollback`]).
    saved: Vec<Saved<N, L>>,
    /// Whether `saved` holds the last changing call's pre-call states (not yet committed).
    pending: bool,
    /// Steps applied to the batch since it was built (cancelled or rolled-back ones not
    /// counted), and its value before the last changing call.
    steps_applied: u64,
    saved_steps_applied: u64,
    /// The lane kernel's instruction set for caller-driven steps (`None`: one environment
    /// at a time). Detected when the batch is built.
    lane_path: Option<LanePath>,
    /// Whether steps spread their chunks over rayon's pool (the default), or step them one
    /// after another on the calling thread ([`Batch::set_parallel`]).
    parallel: bool,
}

/// One chunk of a batch's per-environment arrays, as [`Batch::advance_chunks`] steps it:
/// environments, controllers, observations, final observations, outcomes, autoreset flags,
/// applied actions and saved states, nested as `zip` pairs them.
type ChunkSlices<'a, const N: usize, const L: usize> = (
    (
        (
            (
                (
                    ((&'a mut [Env<N, L>], &'a mut [Raibert<L>]), &'a mut [f32]),
                    &'a mut [f32],
                ),
                &'a mut [StepOutcome<L>],
            ),
            &'a mut [bool],
        ),
        &'a mut [f32],
    ),
    &'a mut [Saved<N, L>],
);

/// One environment as it was before a call changed it: what a step changes (the
/// environment's [`Progress`] and its controller), its robot's parameters when a reset in
/// the call is about to redraw it (randomisation on: a reset changes nothing else outside
/// the progress), and the whole environment when a restore is about to replace it. So a step
/// does not copy the robot (copying whole environments, 1024 × ~2 KiB a step, was ~4 % of
/// a lane batch step's profile in `batch::save` and its `memcpy`, and streamed the batch's
/// memory through the cache twice), and nothing beyond the progress is held where it is
/// never needed: a whole copy kept inline for every environment doubled its memory (a
/// server with 100 000 hoppers held 7.6 KB per environment; without it and with the robot
/// shared, ~3.2 KB).
#[derive(Clone, Debug, Default)]
struct Saved<const N: usize, const L: usize> {
    /// Before the call (`None`: the call has not touched this environment).
    progress: Option<(Progress<N, L>, Raibert<L>)>,
    /// The parameters of the robot before a reset in the call redrew it, valid while
    /// `robot_kept` (a rollback rebuilds the robot from them: a third of its size to keep).
    /// Boxed on the environment's first such reset and reused by the later ones, so that
    /// stepping a randomised batch allocates nothing once each environment has reset once.
    robot_params: Option<Box<RobotParams>>,
    robot_kept: bool,
    /// The whole environment before a restore in the call replaced it (restores are
    /// single calls, not steps: allocated per restore, dropped at the batch's next
    /// changing call).
    whole: Option<Box<Env<N, L>>>,
}

impl<const N: usize, const L: usize> Saved<N, L> {
    /// Forgets what the previous call kept (the parameters' box stays, for reuse).
    fn forget(&mut self) {
        self.progress = None;
        self.robot_kept = false;
        self.whole = None;
    }

    /// Before a call first changes `env` or `controller`.
    fn keep(&mut self, env: &Env<N, L>, controller: &Raibert<L>) {
        self.forget();
        self.progress = Some((env.progress(), *controller));
    }

    /// Before a reset changes `env`, in a call that [`keep`](Self::keep) started: a reset
    /// changes only the environment's progress, and its robot when randomisation redraws
    /// it ([`Progress`]), so the robot's parameters are kept only then (a step leaves the
    /// robot alone, so it is as it was before the call).
    fn keep_robot_before_reset(&mut self, env: &Env<N, L>) {
        debug_assert!(
            self.progress.is_some(),
            "kept before keep is never restored"
        );
        if !env.resets_redraw_the_robot() || self.robot_kept {
            return;
        }
        let params = *env.robot().params();
        match &mut self.robot_params {
            Some(kept) => **kept = params,
            None => self.robot_params = Some(Box::new(params)),
        }
        self.robot_kept = true;
    }

    /// Before a restore replaces all of `env`, in a call that [`keep`](Self::keep)
    /// started.
    fn keep_whole(&mut self, env: &Env<N, L>) {
        debug_assert!(
            self.progress.is_some(),
            "kept before keep is never restored"
        );
        if self.whole.is_none() {
            self.whole = Some(Box::new(env.clone()));
        }
    }

    /// Before a reset first changes `env` and `controller`: both [`keep`](Self::keep) and
    /// [`keep_robot_before_reset`](Self::keep_robot_before_reset).
    fn keep_before_reset(&mut self, env: &Env<N, L>, controller: &Raibert<L>) {
        self.keep(env, controller);
        self.keep_robot_before_reset(env);
    }

    /// Puts `env` and `controller` back as [`keep`](Self::keep) found them and forgets
    /// them; `false` (changing nothing) if the call did not touch them.
    fn restore(&mut self, env: &mut Env<N, L>, controller: &mut Raibert<L>) -> bool {
        let Some((progress, saved_controller)) = self.progress.take() else {
            return false;
        };
        if let Some(whole) = self.whole.take() {
            *env = *whole;
        } else if self.robot_kept {
            let params = self
                .robot_params
                .as_deref()
                .expect("kept parameters have their box");
            env.put_back_robot(params);
        }
        self.robot_kept = false;
        env.restore_progress(&progress);
        *controller = saved_controller;
        true
    }
}

/// Who drives the environments in [`Batch::step_baseline`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Baseline<'a> {
    /// The environments the Raibert controller drives (`None`: all of them). The others
    /// take the caller's actions.
    pub mask: Option<&'a [bool]>,
    /// Residual mode: on the baseline's environments the caller's action (normalised, like
    /// a [`Batch::step`] action) is added to Raibert's command before saturation.
    pub residual: bool,
}

/// What to start the next episode with, per environment, in [`Batch::reset_with`].
#[derive(Clone, Copy, Debug, Default)]
pub struct ResetOptions<'a> {
    /// Which environments reset (`None`: all).
    pub mask: Option<&'a [bool]>,
    /// Seed per environment (length `n`; entries of unmasked envs are ignored).
    pub seeds: Option<&'a [u64]>,
    /// Command per environment instead of the sampled one (length `n`).
    pub commands: Option<&'a [Command]>,
}

impl<const N: usize, const L: usize> Batch<N, L> {
    /// `n` environments with `config`, env `i` seeded `seed + i`, with baseline controllers
    /// of the gains scheduled for the configuration ([`RaibertParams::scheduled`]). They
    /// start un-reset.
    pub fn new(
        config: &ValidConfig,
        n: usize,
        seed: u64,
        autoreset: AutoresetMode,
    ) -> Result<Self> {
        let raibert = RaibertParams::scheduled(&config.get().robot);
        Self::with_baseline(config, raibert, n, seed, autoreset)
    }

    /// [`new`](Self::new) with the baseline controllers' gains given.
    pub fn with_baseline(
        config: &ValidConfig,
        raibert: RaibertParams,
        n: usize,
        seed: u64,
        autoreset: AutoresetMode,
    ) -> Result<Self> {
        let first = Env::new(config, seed)?;
        // Un-reset environments of one configuration differ only in their seeds, and
        // hold its first command.
        let controller = Raibert::new(raibert, first.command())?;
        let envs: Vec<_> = (0..n)
            .map(|i| first.with_seed(seed.wrapping_add(i as u64)))
            .collect();
        let d = observation_len(L);
        Ok(Self {
            envs,
            controllers: vec![controller; n],
            autoreset,
            observations: vec![0.0; n * d],
            final_observations: vec![0.0; n * d],
            outcomes: vec![StepOutcome::default(); n],
            autoreset_now: vec![false; n],
            applied_actions: vec![0.0; n * Self::action_len()],
            saved: vec![Saved::default(); n],
            pending: false,
            steps_applied: 0,
            saved_steps_applied: 0,
            lane_path: Some(LanePath::detect()),
            parallel: true,
        })
    }

    /// Steps applied to the batch since it was built (Step and BaselineStep calls that
    /// completed and were not rolled back).
    pub fn steps_applied(&self) -> u64 {
        self.steps_applied
    }

    /// Substeps one step of the whole batch costs (the sum over its environments).
    pub fn substeps_per_step(&self) -> u64 {
        self.envs.iter().map(Env::substeps_per_step).sum()
    }

    /// Starts a call that may change the batch: forgets the previous call's saved states.
    fn begin(&mut self) {
        for saved in &mut self.saved {
            saved.forget();
        }
        self.saved_steps_applied = self.steps_applied;
        self.pending = true;
    }

    /// Keeps the last changing call: [`rollback`](Self::rollback) no longer undoes it.
    pub fn commit(&mut self) {
        self.pending = false;
    }

    /// Undoes the last call that changed the batch (reset, step or restore), unless it was
    /// committed: the environments it touched (state, RNG, counters, episode reports, and
    /// the whole environment where it reset or restored one), their controllers and the
    /// step count are as before that call, and their observations are rewritten from
    /// them, so the next call continues as if the undone one never ran. The undone call's
    /// other outputs — [`outcomes`](Self::outcomes),
    /// [`final_observations`](Self::final_observations),
    /// [`autoreset_now`](Self::autoreset_now), [`applied_actions`](Self::applied_actions) —
    /// are not restored: they describe a call that failed, the next step writes them
    /// afresh, and only a step's answer reads them. The service calls it when a call fails after the batch
    /// changed (its answer could not be built, or it panicked), and commits every call
    /// that succeeded. A no-op when there is nothing to undo.
    pub fn rollback(&mut self) {
        if !std::mem::take(&mut self.pending) {
            return;
        }
        let d = observation_len(L);
        self.envs
            .par_iter_mut()
            .zip(self.controllers.par_iter_mut())
            .zip(self.observations.par_chunks_mut(d))
            .zip(self.saved.par_iter_mut())
            .for_each(|(((env, controller), obs), saved)| {
                if saved.restore(env, controller) {
                    env.observe(obs);
                }
            });
        self.steps_applied = self.saved_steps_applied;
    }

    /// The instruction set caller-driven steps use, W environments at a time (`None`: one
    /// at a time, the scalar path).
    pub fn lane_path(&self) -> Option<LanePath> {
        self.lane_path
    }

    /// Chooses the lane path (`None`: the scalar path). A path the CPU lacks falls back to
    /// the baseline build; results are the same bits on every path.
    pub fn set_lane_path(&mut self, path: Option<LanePath>) {
        self.lane_path = path;
    }

    /// Whether steps spread their chunks of environments over rayon's pool (`true`, the
    /// default) or step them one after another on the calling thread. The results are the
    /// same bits either way. A small batch stepped from a thread with other work to do
    /// (the server's I/O thread) is better off on that thread: a parallel step called from
    /// outside the pool hands its chunks to pool workers and waits, two wake-ups per step,
    /// after which the workers spin for a while on cores the caller's client could use
    /// (session 23: ~30 % of a served 8-hopper batch's CPU was their `sched_yield`).
    pub fn set_parallel(&mut self, parallel: bool) {
        self.parallel = parallel;
    }

    /// Bytes the batch holds per environment, in all its per-environment arrays: the
    /// environment, its controller, observations, final observations, outcome, flags,
    /// applied actions and the copy that [`rollback`](Self::rollback) keeps of what a
    /// step changes. The robot model and the parameters randomisation draws from are not
    /// in it: the batch's environments share one of each ([`Env`]). With randomisation on,
    /// each environment that has reset holds a robot of its own on the heap
    /// (`size_of::<Robot<N, L>>()`) and a boxed copy of its parameters for the rollback
    /// (`size_of::<RobotParams>()`), both reused by every later reset; a restore holds a
    /// boxed copy of the environment it replaced (`size_of::<Env<N, L>>()`) until the
    /// batch's next changing call.
    pub const fn bytes_per_env() -> usize {
        use std::mem::size_of;
        size_of::<Env<N, L>>()
            + size_of::<Raibert<L>>()
            + 2 * observation_len(L) * size_of::<f32>()
            + size_of::<StepOutcome<L>>()
            + size_of::<bool>()
            + 2 * L * size_of::<f32>()
            + size_of::<Saved<N, L>>()
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The autoreset mode.
    pub fn autoreset_mode(&self) -> AutoresetMode {
        self.autoreset
    }

    /// Observation length per environment.
    pub const fn observation_len() -> usize {
        observation_len(L)
    }

    /// Action length per environment (hips then legs).
    pub const fn action_len() -> usize {
        2 * L
    }

    /// The environments.
    pub fn envs(&self) -> &[Env<N, L>] {
        &self.envs
    }

    /// Flat `[n, obs_len]` observations after the last reset or step.
    pub fn observations(&self) -> &[f32] {
        &self.observations
    }

    /// Flat `[n, obs_len]` final observations (same-step mode; rows valid where the env ended).
    pub fn final_observations(&self) -> &[f32] {
        &self.final_observations
    }

    /// Per-env results of the last step.
    pub fn outcomes(&self) -> &[StepOutcome<L>] {
        &self.outcomes
    }

    /// Per env: whether the last step reset it automatically.
    pub fn autoreset_now(&self) -> &[bool] {
        &self.autoreset_now
    }

    /// Flat `[n, 2L]` normalised actions applied in the last step: the caller's (clamped
    /// to [-1, 1]) or, on the baseline's environments, the mean over the step's control
    /// ticks of Raibert's saturated command divided by its full scale.
    pub fn applied_actions(&self) -> &[f32] {
        &self.applied_actions
    }

    /// Resets the environments selected by `mask` (all when `None`). With `seed`, env `i`
    /// is re-seeded `seed + i` first.
    pub fn reset(&mut self, mask: Option<&[bool]>, seed: Option<u64>) -> Result<()> {
        self.check_mask(mask)?;
        self.begin();
        let d = observation_len(L);
        self.envs
            .par_iter_mut()
            .zip(self.controllers.par_iter_mut())
            .zip(self.observations.par_chunks_mut(d))
            .zip(self.saved.par_iter_mut())
            .enumerate()
            .filter(|(i, _)| mask.is_none_or(|m| m[*i]))
            .try_for_each(|(i, (((env, controller), obs), saved))| {
                saved.keep_before_reset(env, controller);
                env.reset(seed.map(|s| s.wrapping_add(i as u64)))?;
                controller.restart(env.command())?;
                env.observe(obs);
                Ok(())
            })
            .inspect_err(|_| self.rollback())
    }

    /// Resets with per-environment seeds and commands (validated first: a bad input
    /// resets nothing).
    pub fn reset_with(&mut self, options: ResetOptions<'_>) -> Result<()> {
        self.check_mask(options.mask)?;
        if let Some(seeds) = options.seeds {
            self.check_len("seeds", seeds.len(), self.len())?;
        }
        if let Some(commands) = options.commands {
            self.check_len("commands", commands.len(), self.len())?;
            for (i, command) in commands.iter().enumerate() {
                check_command(&format!("commands[{i}]"), *command)?;
            }
        }
        self.begin();
        let d = observation_len(L);
        self.envs
            .par_iter_mut()
            .zip(self.controllers.par_iter_mut())
            .zip(self.observations.par_chunks_mut(d))
            .zip(self.saved.par_iter_mut())
            .enumerate()
            .filter(|(i, _)| options.mask.is_none_or(|m| m[*i]))
            .try_for_each(|(i, (((env, controller), obs), saved))| {
                saved.keep_before_reset(env, controller);
                let seed = options.seeds.map(|s| s[i]);
                env.reset_with(seed, options.commands.map(|c| c[i]))?;
                controller.restart(env.command())?;
                env.observe(obs);
                Ok(())
            })
            .inspect_err(|_| self.rollback())
    }

    fn check_mask(&self, mask: Option<&[bool]>) -> Result<()> {
        match mask {
            Some(mask) => self.check_len("mask", mask.len(), self.len()),
            None => Ok(()),
        }
    }

    fn check_len(&self, field: &str, got: usize, expected: usize) -> Result<()> {
        if got == expected {
            Ok(())
        } else {
            Err(Error::Shape {
                field: field.into(),
                got,
                expected,
            })
        }
    }

    fn check_actions(&self, actions: &[f32]) -> Result<()> {
        self.check_len("actions", actions.len(), self.len() * Self::action_len())?;
        match actions.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(Error::NotFinite {
                field: "actions".into(),
                index,
                value: f64::from(actions[index]),
            }),
            None => Ok(()),
        }
    }

    fn check_steppable(&self) -> Result<()> {
        let disabled = self.autoreset == AutoresetMode::Disabled;
        match self
            .envs
            .iter()
            .position(|e| !e.started() || (disabled && e.needs_reset()))
        {
            Some(index) => Err(Error::NeedsReset { index }),
            None => Ok(()),
        }
    }

    /// Steps every environment with flat `[n, 2L]` normalised actions. Validates the
    /// whole input first, so a bad action changes nothing.
    pub fn step(&mut self, actions: &[f32]) -> Result<()> {
        self.step_unless(actions, &AtomicBool::new(false))
    }

    /// [`step`](Self::step), abandoned as soon as `cancel` is set: every environment checks
    /// it at each control tick, and a cancelled step leaves the batch as
    /// [`rollback`](Self::rollback) restores it (environments, controllers, observations
    /// and step count as before the call) and returns [`Error::Cancelled`].
    pub fn step_unless(&mut self, actions: &[f32], cancel: &AtomicBool) -> Result<()> {
        self.check_actions(actions)?;
        self.check_steppable()?;
        self.advance(Some(actions), None, false, cancel)
    }

    /// Steps with the Raibert baseline acting on the environments `baseline.mask` selects;
    /// the others (and, in residual mode, the baseline's too) take `actions`. Validated
    /// first: a bad input changes nothing.
    pub fn step_baseline(&mut self, actions: Option<&[f32]>, baseline: Baseline<'_>) -> Result<()> {
        self.step_baseline_unless(actions, baseline, &AtomicBool::new(false))
    }

    /// [`step_baseline`](Self::step_baseline), abandoned as soon as `cancel` is set (as in
    /// [`step_unless`](Self::step_unless)).
    pub fn step_baseline_unless(
        &mut self,
        actions: Option<&[f32]>,
        baseline: Baseline<'_>,
        cancel: &AtomicBool,
    ) -> Result<()> {
        self.check_mask(baseline.mask)?;
        let everyone = baseline.mask.is_none_or(|m| m.iter().all(|&b| b));
        match actions {
            Some(actions) => self.check_actions(actions)?,
            None if baseline.residual => {
                return Err(Error::InvalidParameter {
                    field: "actions".into(),
                    reason: "residual mode adds the caller's actions to the baseline's: give them"
                        .into(),
                });
            }
            None if !everyone => {
                return Err(Error::InvalidParameter {
                    field: "actions".into(),
                    reason: "environments outside the baseline mask need actions".into(),
                });
            }
            None => {}
        }
        self.check_steppable()?;
        self.advance(actions, Some(baseline.mask), baseline.residual, cancel)
    }

    /// The validated step. `baseline`: `None` when the caller drives every env, otherwise
    /// the mask of the baseline's envs (`Some(None)`: all).
    fn advance(
        &mut self,
        actions: Option<&[f32]>,
        baseline: Option<Option<&[bool]>>,
        residual: bool,
        cancel: &AtomicBool,
    ) -> Result<()> {
        self.begin();
        // Caller-driven steps go through the lane kernel, W environments per chunk;
        // baseline steps (whose controller reads every tick's state) stay scalar.
        let advanced = match self.lane_path.filter(|_| baseline.is_none()) {
            Some(path) if path.width() == 8 => {
                self.advance_chunks::<8>(actions, baseline, residual, Some(path), cancel)
            }
            Some(path) => self.advance_chunks::<4>(actions, baseline, residual, Some(path), cancel),
            None => self.advance_chunks::<1>(actions, baseline, residual, None, cancel),
        };
        if let Err(e) = advanced {
            self.rollback();
            return Err(e);
        }
        if cancel.load(Ordering::Relaxed) {
            self.rollback();
            return Err(Error::Cancelled);
        }
        self.steps_applied += 1;
        Ok(())
    }

    /// [`advance`](Self::advance) in chunks of `W` environments: each chunk's
    /// environments start (or autoreset), step — in lanes on `path` when all `W` step and
    /// the lane kernel covers their robots, else one by one — and finish. Every
    /// environment's result is the same as stepping it alone.
    fn advance_chunks<const W: usize>(
        &mut self,
        actions: Option<&[f32]>,
        baseline: Option<Option<&[bool]>>,
        residual: bool,
        path: Option<LanePath>,
        cancel: &AtomicBool,
    ) -> Result<()> {
        let (d, a) = (observation_len(L), Self::action_len());
        let mode = self.autoreset;
        let keep_going = || !cancel.load(Ordering::Relaxed);
        let step_chunk = |(
            c,
            (((((((envs, controllers), obs), final_obs), outcomes), reset_now), applied), saved),
        ): (usize, ChunkSlices<'_, N, L>)|
         -> Result<()> {
            let n = envs.len();
            let mut steps = [false; W];
            for j in 0..n {
                if !keep_going() {
                    return Ok(());
                }
                let (env, controller) = (&mut envs[j], &mut controllers[j]);
                saved[j].keep(env, controller);
                reset_now[j] = false;
                if env.needs_reset() {
                    // Next-step autoreset: this step only resets.
                    saved[j].keep_robot_before_reset(env);
                    env.reset(None)?;
                    controller.restart(env.command())?;
                    env.observe(&mut obs[j * d..(j + 1) * d]);
                    outcomes[j] = StepOutcome::default();
                    applied[j * a..(j + 1) * a].fill(0.0);
                    reset_now[j] = true;
                } else {
                    steps[j] = true;
                }
            }
            let chunk_actions = actions.map(|all| &all[c * W * a..(c * W + n) * a]);
            let in_lanes = match (path, chunk_actions) {
                (Some(path), Some(chunk_actions)) if n == W && steps == [true; W] => {
                    step_in_lanes::<N, L, W>(envs, chunk_actions, applied, path, keep_going)
                }
                _ => None,
            };
            let stepped: [Option<StepOutcome<L>>; W] = in_lanes.unwrap_or_else(|| {
                std::array::from_fn(|j| {
                    if !steps[j] {
                        return None;
                    }
                    let i = c * W + j;
                    let action = chunk_actions.map(|all| &all[j * a..(j + 1) * a]);
                    let applied = &mut applied[j * a..(j + 1) * a];
                    let (env, controller) = (&mut envs[j], &mut controllers[j]);
                    let by_baseline = baseline.is_some_and(|mask| mask.is_none_or(|m| m[i]));
                    if by_baseline {
                        step_by_baseline(
                            env,
                            controller,
                            action.filter(|_| residual),
                            applied,
                            keep_going,
                        )
                    } else {
                        let action =
                            action.expect("validated: envs outside the baseline have actions");
                        for (out, v) in applied.iter_mut().zip(action) {
                            *out = v.clamp(-1.0, 1.0);
                        }
                        let drive = env.drive_from_action(action);
                        env.step_while(|_, _| drive, keep_going)
                    }
                })
            });
            for (j, stepped) in stepped.into_iter().enumerate().take(n) {
                let Some(stepped) = stepped else {
                    continue;
                };
                let obs = &mut obs[j * d..(j + 1) * d];
                let (env, controller) = (&mut envs[j], &mut controllers[j]);
                outcomes[j] = stepped;
                env.observe(obs);
                if mode == AutoresetMode::SameStep && (stepped.terminated || stepped.truncated) {
                    final_obs[j * d..(j + 1) * d].copy_from_slice(obs);
                    saved[j].keep_robot_before_reset(env);
                    env.reset(None)?;
                    controller.restart(env.command())?;
                    env.observe(obs);
                    reset_now[j] = true;
                }
            }
            Ok(())
        };
        // The per-environment arrays in chunks of W environments, zipped as `ChunkSlices`,
        // by `$chunks` (`chunks_mut` or rayon's `par_chunks_mut`).
        macro_rules! chunks {
            ($chunks:ident) => {
                self.envs
                    .$chunks(W)
                    .zip(self.controllers.$chunks(W))
                    .zip(self.observations.$chunks(d * W))
                    .zip(self.final_observations.$chunks(d * W))
                    .zip(self.outcomes.$chunks(W))
                    .zip(self.autoreset_now.$chunks(W))
                    .zip(self.applied_actions.$chunks(a * W))
                    .zip(self.saved.$chunks(W))
                    .enumerate()
            };
        }
        if !self.parallel || self.envs.len() <= W {
            // On the calling thread. A parallel iterator called from outside the pool (the
            // server's inline placement, an in-process caller) would hand even one chunk to
            // a pool worker and wait for it: two thread wake-ups, more than one hopper's
            // physics.
            return chunks!(chunks_mut).try_for_each(step_chunk);
        }
        chunks!(par_chunks_mut).try_for_each(step_chunk)
    }

    /// An exact, self-contained snapshot of environment `index` (its parameters, state,
    /// RNG, episode counters and baseline controller) as JSON bytes.
    pub fn snapshot(&self, index: usize) -> Result<Vec<u8>> {
        self.check_index(index)?;
        let snapshot = SnapshotRef {
            env: &self.envs[index],
            controller: &self.controllers[index],
        };
        serde_json::to_vec(&snapshot).map_err(|e| Error::Snapshot(e.to_string()))
    }

    /// Restores environment `index` from [`snapshot`](Self::snapshot) bytes (of a batch of
    /// the same robot) and rewrites its observation row.
    ///
    /// Every field is checked before anything changes: the configuration against
    /// [`ValidConfig`], the robot against its configuration, the state, counters and
    /// episode statistics for finite values within the published bounds, the controller's
    /// gains and state. Bytes that fail are [`Error::Snapshot`], naming what failed.
    pub fn restore(&mut self, index: usize, bytes: &[u8]) -> Result<()> {
        self.check_index(index)?;
        let snapshot: Snapshot<N, L> = serde_json::from_slice(bytes).map_err(|e| {
            // serde's messages name Rust types; keep only where the bytes went wrong.
            Error::Snapshot(format!(
                "not readable at line {} column {}",
                e.line(),
                e.column()
            ))
        })?;
        snapshot
            .env
            .check_restored()
            .and_then(|()| snapshot.controller.check_restored())
            .map_err(|e| Error::Snapshot(e.to_string()))?;
        self.begin();
        self.saved[index].keep(&self.envs[index], &self.controllers[index]);
        self.saved[index].keep_whole(&self.envs[index]);
        let d = observation_len(L);
        self.envs[index] = snapshot.env;
        self.controllers[index] = snapshot.controller;
        self.envs[index].observe(&mut self.observations[index * d..(index + 1) * d]);
        Ok(())
    }

    fn check_index(&self, index: usize) -> Result<()> {
        if index < self.len() {
            Ok(())
        } else {
            Err(Error::InvalidParameter {
                field: "env_index".into(),
                reason: format!("{index} is out of range for a batch of {}", self.len()),
            })
        }
    }
}

/// Steps `env` with Raibert acting at every control tick, plus `residual` (normalised)
/// when given; writes the mean normalised command applied into `applied`.
fn step_by_baseline<const N: usize, const L: usize>(
    env: &mut Env<N, L>,
    controller: &mut Raibert<L>,
    residual: Option<&[f32]>,
    applied: &mut [f32],
    keep_going: impl Fn() -> bool,
) -> Option<StepOutcome<L>> {
    controller.follow(env.command());
    let controller_before = *controller;
    let offset = residual.map_or_else(Drive::default, |r| env.drive_from_action(r));
    let (hip_scale, leg_scale) = env.action_scale();
    let mut sum = Drive::<L>::default();
    let outcome = env.step_while(
        |robot, state| {
            let mut drive = controller.act(robot, state);
            for k in 0..L {
                drive.hip[k] += offset.hip[k];
                drive.leg[k] += offset.leg[k];
            }
            let drive = robot.saturate(&drive);
            for k in 0..L {
                sum.hip[k] += drive.hip[k];
                sum.leg[k] += drive.leg[k];
            }
            drive
        },
        keep_going,
    )?;
    if outcome.diverged {
        // The step was undone, so nothing was applied, and the controller is undone with
        // it: its commands and hop records on the way to the divergence may not even be
        // finite (a snapshot would carry them, and not restore).
        *controller = controller_before;
        applied.fill(0.0);
        return Some(outcome);
    }
    let ticks = env.robot().ticks_per_step() as f64;
    for k in 0..L {
        applied[k] = (sum.hip[k] / ticks / hip_scale) as f32;
        applied[L + k] = (sum.leg[k] / ticks / leg_scale) as f32;
    }
    Some(outcome)
}

/// Steps the `W` environments `envs` with their normalised `actions` (flat `[W, 2L]`)
/// through the lane kernel on `path`, writing the applied actions; `None` when the lane
/// kernel does not cover their robots (the caller steps them one by one). An entry is
/// `None` when the step was abandoned (`keep_going` answered false), leaving the states
/// as they were.
fn step_in_lanes<const N: usize, const L: usize, const W: usize>(
    envs: &mut [Env<N, L>],
    actions: &[f32],
    applied: &mut [f32],
    path: LanePath,
    keep_going: impl Fn() -> bool,
) -> Option<[Option<StepOutcome<L>>; W]> {
    let envs: &mut [Env<N, L>; W] = envs.try_into().ok()?;
    let lanes = RobotLanes::gather(envs.each_ref().map(Env::robot))?;
    let a = 2 * L;
    let drives: [Drive<L>; W] = std::array::from_fn(|j| {
        let env = &envs[j];
        env.robot()
            .saturate(&env.drive_from_action(&actions[j * a..(j + 1) * a]))
    });
    for (out, v) in applied.iter_mut().zip(actions) {
        *out = v.clamp(-1.0, 1.0);
    }
    let before: [RobotState<N, L>; W] = envs.each_ref().map(|env| *env.state());
    let mut state = RobotLanes::gather_states(before.each_ref());
    let drive = RobotLanes::<N, L, _>::gather_drives(drives.each_ref());
    let ticks = envs[0].robot().ticks_per_step();
    if !lanes.control_ticks_on(path, &mut state, &drive, ticks, &keep_going) {
        return Some([None; W]);
    }
    RobotLanes::scatter_states(&state, envs.each_mut().map(Env::state_mut));
    let mut j = 0;
    Some(envs.each_mut().map(|env| {
        let outcome = env.finish_step(&before[j]);
        j += 1;
        Some(outcome)
    }))
}

/// What [`Batch::snapshot`] writes.
#[derive(serde::Serialize)]
struct SnapshotRef<'a, const N: usize, const L: usize> {
    env: &'a Env<N, L>,
    controller: &'a Raibert<L>,
}

/// What [`Batch::restore`] reads.
#[derive(serde::Deserialize)]
struct Snapshot<const N: usize, const L: usize> {
    env: Env<N, L>,
    controller: Raibert<L>,
}
