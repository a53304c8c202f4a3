//! DAgger's aggregated dataset: past rollouts, each labelled by the expert at every step, kept
//! so that imitation learns from every state the policy has visited rather than only from the
//! latest rollout (Ross et al., "A Reduction of Imitation Learning and Structured Prediction to
//! No-Regret Online Learning", 2011: the learner is trained on the union of all rounds' data).
//!
//! Rollouts are kept whole, so the recurrent policy is unrolled over the same sequences it saw,
//! from the recurrent state the acting policy had at the rollout's start (the "stored state" of
//! Kapturowski et al., R2D2, 2019: stale for older rollouts, exact at episode starts, where the
//! state is reset). Depth is stored as 16-bit fixed point of the normalised [0, 1] input (an
//! error under 1e-5, a quarter of the memory of f32). The buffer is a ring: once full, the oldest
//! rollout makes room. It lives in memory only: a resumed run starts it empty again.

use super::storage::RolloutStorage;
use crate::policy::RecurrentState;
use sim::rng::Rng;

/// `[phase.replay]`: how much of the past a phase keeps and how often it learns from it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    /// Frames the buffer holds (rounded down to whole rollouts; at least one rollout).
    pub capacity_frames: usize,
    /// Past rollouts drawn at random and learned from (imitation only) after each update.
    pub rollouts_per_update: usize,
}

/// One stored rollout: what imitation needs of it.
struct Stored {
    depth: Vec<u16>,
    goal: Vec<f32>,
    prev_action: Vec<u32>,
    collided: Vec<u32>,
    expert: Vec<u32>,
    terminated: Vec<Vec<bool>>,
    truncated: Vec<Vec<bool>>,
    done_before: Vec<bool>,
    start_state: RecurrentState,
}

/// The ring of stored rollouts.
pub struct Replay {
    capacity: usize,
    items: Vec<Stored>,
    next: usize,
}

const SCALE: f32 = u16::MAX as f32;

impl Replay {
    /// A buffer of `capacity_frames / frames_per_rollout` rollouts (at least one).
    pub fn new(capacity_frames: usize, frames_per_rollout: usize) -> Self {
        Self {
            capacity: (capacity_frames / frames_per_rollout.max(1)).max(1),
            items: Vec::new(),
            next: 0,
        }
    }

    /// Rollouts held now.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Rollouts the buffer holds when full.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Keeps a copy of the full rollout `r` (the oldest one makes room once the buffer is full).
    pub fn push(&mut self, r: &RolloutStorage) {
        assert_eq!(r.len, r.steps, "only full rollouts are kept");
        let stored = Stored {
            depth: r
                .depth
                .iter()
                .map(|&v| (v.clamp(0.0, 1.0) * SCALE).round() as u16)
                .collect(),
            goal: r.goal.clone(),
            prev_action: r.prev_action.clone(),
            collided: r.collided.clone(),
            expert: r.expert.clone(),
            terminated: r.terminated.clone(),
            truncated: r.truncated.clone(),
            done_before: r.done_before.clone(),
            start_state: r
                .start_state
                .as_ref()
                .expect("a full rollout has its start state")
                .detach(),
        };
        if self.items.len() < self.capacity {
            self.items.push(stored);
        } else {
            self.items[self.next] = stored;
        }
        self.next = (self.next + 1) % self.capacity;
    }

    /// Writes a stored rollout drawn at random into `out` (of the same shape), ready for an
    /// imitation-only [`update`](super::update::update): the expert's labels, the observations,
    /// the episode ends and the start state. Its actions, log-probabilities and values are left
    /// zero (no PPO term reads them when the PPO weight and the value coefficient are zero).
    pub fn draw_into(&self, rng: &mut Rng, out: &mut RolloutStorage) {
        assert!(!self.items.is_empty(), "draw from an empty replay");
        let s = &self.items[rng.below(self.items.len())];
        assert_eq!(
            out.depth.len(),
            s.depth.len(),
            "a rollout of the same shape"
        );
        for (o, &q) in out.depth.iter_mut().zip(&s.depth) {
            *o = q as f32 / SCALE;
        }
        out.goal.copy_from_slice(&s.goal);
        out.prev_action.copy_from_slice(&s.prev_action);
        out.collided.copy_from_slice(&s.collided);
        out.expert.copy_from_slice(&s.expert);
        out.actions.copy_from_slice(&s.expert);
        out.log_probs.fill(0.0);
        out.values.fill(0.0);
        out.terminated.clone_from(&s.terminated);
        out.truncated.clone_from(&s.truncated);
        for t in 0..out.steps {
            out.rewards[t].fill(0.0);
            out.truncated_values[t].fill(0.0);
        }
        out.done_before.clone_from(&s.done_before);
        out.start_state = Some(s.start_state.clone());
        out.len = out.steps;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::PolicyConfig;
    use candle_core::Device;

    fn rollout(steps: usize, envs: usize, px: usize, tag: f32) -> RolloutStorage {
        let cfg = PolicyConfig {
            hidden: 4,
            layers: 2,
            ..PolicyConfig::default()
        };
        let mut r = RolloutStorage::new(steps, envs, px);
        r.begin(
            RecurrentState::zeros(&cfg, envs, &Device::Cpu).unwrap(),
            vec![true; envs],
        );
        for (i, d) in r.depth.iter_mut().enumerate() {
            *d = ((i as f32 * 0.37 + tag).sin() * 0.5 + 0.5).clamp(0.0, 1.0);
        }
        for (i, e) in r.expert.iter_mut().enumerate() {
            *e = (i as u32 + tag as u32) % 4;
        }
        r.goal.fill(tag);
        r.terminated[steps - 1][0] = true;
        r.len = steps;
        r
    }

    #[test]
    fn a_drawn_rollout_is_the_stored_one_within_the_quantisation() {
        let (steps, envs, px) = (3, 2, 5);
        let mut replay = Replay::new(steps * envs, steps * envs);
        let r = rollout(steps, envs, px, 1.0);
        replay.push(&r);
        let mut out = RolloutStorage::new(steps, envs, px);
        replay.draw_into(&mut Rng::new(0), &mut out);
        for (a, b) in out.depth.iter().zip(&r.depth) {
            assert!((a - b).abs() <= 0.5 / SCALE + 1e-7, "{a} vs {b}");
        }
        assert_eq!(out.expert, r.expert);
        assert_eq!(out.goal, r.goal);
        assert_eq!(out.dones(), r.dones());
        assert_eq!(out.done_before, r.done_before);
        assert_eq!(out.len, steps);
    }

    #[test]
    fn the_ring_replaces_the_oldest_rollout_once_full() {
        let (steps, envs, px) = (2, 1, 3);
        let mut replay = Replay::new(2 * steps * envs, steps * envs);
        assert_eq!(replay.capacity(), 2);
        for tag in [1.0, 2.0, 3.0] {
            replay.push(&rollout(steps, envs, px, tag));
        }
        assert_eq!(replay.len(), 2);
        // Rollout 1 went; 3 took its place and 2 stayed.
        let mut seen = std::collections::BTreeSet::new();
        let mut out = RolloutStorage::new(steps, envs, px);
        let mut rng = Rng::new(7);
        for _ in 0..50 {
            replay.draw_into(&mut rng, &mut out);
            seen.insert(out.goal[0] as u32);
        }
        assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![2, 3]);
    }
}
