//! N environments of one robot stepped together (envpool-style): in parallel on the
//! rayon pool, writing observations and step results into preallocated flat buffers.
//!
//! Environment `i` is seeded `seed + i`; each owns its RNG, so results do not depend on
//! how many threads step the batch. Nothing allocates inside [`Batch::step`].

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::task::{Env, EnvConfig, StepOutcome, observation_len};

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
    autoreset: AutoresetMode,
    /// Flat `[n, obs_len]` observations.
    observations: Vec<f32>,
    /// Flat `[n, obs_len]` final observations of envs that ended this step (same-step mode).
    final_observations: Vec<f32>,
    outcomes: Vec<StepOutcome<L>>,
    /// Per env: it was reset inside the last step (next-step or same-step autoreset).
    autoreset_now: Vec<bool>,
}

impl<const N: usize, const L: usize> Batch<N, L> {
    /// `n` environments with `config`, env `i` seeded `seed + i`. They start un-reset.
    pub fn new(config: &EnvConfig, n: usize, seed: u64, autoreset: AutoresetMode) -> Result<Self> {
        let envs = (0..n)
            .map(|i| Env::new(config, seed.wrapping_add(i as u64)))
            .collect::<Result<Vec<_>>>()?;
        let d = observation_len(L);
        Ok(Self {
            envs,
            autoreset,
            observations: vec![0.0; n * d],
            final_observations: vec![0.0; n * d],
            outcomes: vec![StepOutcome::default(); n],
            autoreset_now: vec![false; n],
        })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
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

    /// Mutable access to one environment (snapshot/restore, commands).
    pub fn env_mut(&mut self, index: usize) -> &mut Env<N, L> {
        &mut self.envs[index]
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

    /// Resets the environments selected by `mask` (all when `None`). With `seed`, env `i`
    /// is re-seeded `seed + i` first.
    pub fn reset(&mut self, mask: Option<&[bool]>, seed: Option<u64>) -> Result<()> {
        if let Some(mask) = mask {
            self.check_len("mask", mask.len(), self.len())?;
        }
        let d = observation_len(L);
        self.envs
            .par_iter_mut()
            .zip(self.observations.par_chunks_mut(d))
            .enumerate()
            .filter(|(i, _)| mask.is_none_or(|m| m[*i]))
            .for_each(|(i, (env, obs))| {
                env.reset(seed.map(|s| s.wrapping_add(i as u64)));
                env.observe(obs);
            });
        Ok(())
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

    /// Steps every environment with flat `[n, 2L]` normalised actions. Validates the
    /// whole input first, so a bad action changes nothing.
    pub fn step(&mut self, actions: &[f32]) -> Result<()> {
        let a = Self::action_len();
        self.check_len("actions", actions.len(), self.len() * a)?;
        if let Some(index) = actions.iter().position(|v| !v.is_finite()) {
            return Err(Error::NotFinite {
                field: "actions".into(),
                index,
                value: f64::from(actions[index]),
            });
        }
        let disabled = self.autoreset == AutoresetMode::Disabled;
        if let Some(index) = self
            .envs
            .iter()
            .position(|e| !e.started() || (disabled && e.needs_reset()))
        {
            return Err(Error::NeedsReset { index });
        }
        let d = observation_len(L);
        let mode = self.autoreset;
        self.envs
            .par_iter_mut()
            .zip(actions.par_chunks(a))
            .zip(self.observations.par_chunks_mut(d))
            .zip(self.final_observations.par_chunks_mut(d))
            .zip(self.outcomes.par_iter_mut())
            .zip(self.autoreset_now.par_iter_mut())
            .for_each(
                |(((((env, action), obs), final_obs), outcome), reset_now)| {
                    *reset_now = false;
                    if env.needs_reset() {
                        // Next-step autoreset: this step only resets.
                        env.reset(None);
                        env.observe(obs);
                        *outcome = StepOutcome::default();
                        *reset_now = true;
                        return;
                    }
                    *outcome = env.step(action);
                    env.observe(obs);
                    if mode == AutoresetMode::SameStep && (outcome.terminated || outcome.truncated)
                    {
                        final_obs.copy_from_slice(obs);
                        env.reset(None);
                        env.observe(obs);
                        *reset_now = true;
                    }
                },
            );
        Ok(())
    }
}
