//! The action integration model (paper section III-D, eqs. 8-10; the authors' `gc_model.py`):
//! a 1-layer LSTM over the previous action (embedded to 32, "no action" at an episode's start)
//! and the collision flag (embedded to 16). At an episode's start its state is set by linear
//! layers from the place-cell code (h0) and the head-direction code (c0) of the start: the
//! start-relative goal, which the agent is given, and yaw 0. Its output x = W (LSTM output)
//! gives the place-cell and head-direction predictions (softmax over the cells) and the feature
//! F_a the policy reads.
//!
//! It is supervised by L_vc = w_p CE(place) + w_h CE(head direction) against the cells of the
//! pose the VO integrated (the goal in the agent's frame and the yaw since the start, as dead
//! reckoned by the VO): never the true pose, and not the AIM's own predictions.

use super::cells::{CellsConfig, HeadDirectionCells, PlaceCells};
use crate::policy::net::ACTIONS;
use candle_core::{Module, Result, Tensor, D};
use candle_nn::{linear, linear_no_bias, Embedding, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// The AIM's sizes (the authors': 256 hidden, 32 + 16 input, F_a of 32).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AimConfig {
    pub hidden: usize,
    pub action_embedding: usize,
    pub collision_embedding: usize,
    /// Width of F_a (the policy's `aim_features`).
    pub features: usize,
    pub cells: CellsConfig,
    /// Weights of the two cross-entropies in L_vc (0.05 and 0.05).
    pub place_weight: f64,
    pub head_weight: f64,
    /// F_a enters the policy attached, so the policy gradient trains the AIM as well as L_vc
    /// (the paper's joint training, Table II row 12; with both weights 0, row 11's "AIM
    /// without L_vc"). Off by default: the authors' code detaches F_a, and the AIM learns from
    /// L_vc alone (row 10's "only L_vc").
    #[serde(default)]
    pub joint: bool,
}

impl Default for AimConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            action_embedding: 32,
            collision_embedding: 16,
            features: 32,
            cells: CellsConfig::default(),
            place_weight: 0.05,
            head_weight: 0.05,
            joint: false,
        }
    }
}

/// The AIM's LSTM state, each (B, hidden).
#[derive(Clone, Debug)]
pub struct AimState {
    pub h: Tensor,
    pub c: Tensor,
}

impl AimState {
    pub fn detach(&self) -> Self {
        Self {
            h: self.h.detach(),
            c: self.c.detach(),
        }
    }

    /// The rows `idx` (u32) only.
    pub fn select(&self, idx: &Tensor) -> Result<Self> {
        Ok(Self {
            h: self.h.index_select(idx, 0)?,
            c: self.c.index_select(idx, 0)?,
        })
    }
}

/// T steps of B episodes, time-major (`t * B + b`).
pub struct AimInput<'a> {
    /// (T * B,) u32 previous-action ids ([`NO_ACTION`](crate::policy::net::NO_ACTION) at an episode's start).
    pub prev_action: &'a Tensor,
    /// (T * B,) u32: 1 where the previous step collided.
    pub collided: &'a Tensor,
    /// (T, B) f32: 1 where an episode starts (the state is set from the start codes there).
    pub resets: &'a Tensor,
    /// (T * B, place cells) f32: the place code of each row's episode start (read at resets).
    pub start_place: &'a Tensor,
}

/// Predictions and F_a of every row, and the state after the last step.
pub struct AimOutput {
    /// (T * B, place cells) and (T * B, head cells) logits.
    pub place_logits: Tensor,
    pub head_logits: Tensor,
    /// (T * B, features).
    pub features: Tensor,
    pub state: AimState,
}

pub struct AimNet {
    pub cfg: AimConfig,
    pub place: PlaceCells,
    pub head: HeadDirectionCells,
    action: Embedding,
    collision: Embedding,
    w_ih: Tensor,
    w_hh: Tensor,
    bias: Tensor,
    init_h: Linear,
    init_c: Linear,
    proj: Linear,
    place_head: Linear,
    head_head: Linear,
    feat: Linear,
}

impl AimNet {
    pub fn new(vb: VarBuilder, cfg: &AimConfig) -> Result<Self> {
        let place = PlaceCells::new(&cfg.cells);
        let head = HeadDirectionCells::new(&cfg.cells);
        let h = cfg.hidden;
        let input = cfg.action_embedding + cfg.collision_embedding;
        let k = 1.0 / (h as f64).sqrt();
        let init = candle_nn::Init::Uniform { lo: -k, up: k };
        let l = vb.pp("lstm");
        Ok(Self {
            action: candle_nn::embedding(ACTIONS + 1, cfg.action_embedding, vb.pp("action"))?,
            collision: candle_nn::embedding(2, cfg.collision_embedding, vb.pp("collision"))?,
            w_ih: l.get_with_hints((4 * h, input), "w_ih", init)?,
            w_hh: l.get_with_hints((4 * h, h), "w_hh", init)?,
            bias: l.get_with_hints(4 * h, "bias", candle_nn::Init::Const(0.0))?,
            init_h: linear(place.len(), h, vb.pp("init_h"))?,
            init_c: linear(head.len(), h, vb.pp("init_c"))?,
            proj: linear_no_bias(h, h, vb.pp("proj"))?,
            place_head: linear(h, place.len(), vb.pp("place"))?,
            head_head: linear(h, head.len(), vb.pp("head"))?,
            feat: linear_no_bias(h, cfg.features, vb.pp("features"))?,
            cfg: cfg.clone(),
            place,
            head,
        })
    }

    /// The state at the start of episodes whose start place codes are `start_place` (B, cells):
    /// h0 from the place code, c0 from the head-direction code of yaw 0.
    pub fn start_state(&self, start_place: &Tensor) -> Result<AimState> {
        let b = start_place.dim(0)?;
        let hd = Tensor::from_vec(
            self.head.code(0.0),
            (1, self.head.len()),
            start_place.device(),
        )?;
        Ok(AimState {
            h: self.init_h.forward(start_place)?,
            c: self
                .init_c
                .forward(&hd)?
                .broadcast_as((b, self.cfg.hidden))?
                .contiguous()?,
        })
    }

    /// Runs T steps of B episodes from `state` (rows where `resets` is 1 start from their start
    /// codes instead).
    pub fn forward(&self, x: &AimInput, state: &AimState) -> Result<AimOutput> {
        let (t, b) = x.resets.dims2()?;
        let hidden = self.cfg.hidden;
        let inp = Tensor::cat(
            &[
                self.action.forward(x.prev_action)?,
                self.collision.forward(x.collided)?,
            ],
            D::Minus1,
        )?;
        // Input projections of every step at once: (T * B, 4 hidden).
        let gx = inp
            .matmul(&self.w_ih.t()?)?
            .broadcast_add(&self.bias)?
            .reshape((t, b, 4 * hidden))?;
        let start = self.start_state(x.start_place)?;
        let (h0, c0) = (
            start.h.reshape((t, b, hidden))?,
            start.c.reshape((t, b, hidden))?,
        );
        let resets = x.resets.unsqueeze(D::Minus1)?;
        let (mut h, mut c) = (state.h.clone(), state.c.clone());
        let mut outs = Vec::with_capacity(t);
        for s in 0..t {
            let r = resets.get(s)?;
            let keep = (1.0 - &r)?;
            h = (h.broadcast_mul(&keep)? + h0.get(s)?.broadcast_mul(&r)?)?;
            c = (c.broadcast_mul(&keep)? + c0.get(s)?.broadcast_mul(&r)?)?;
            let g = (gx.get(s)? + h.matmul(&self.w_hh.t()?)?)?;
            let gi = candle_nn::ops::sigmoid(&g.narrow(1, 0, hidden)?)?;
            let gf = candle_nn::ops::sigmoid(&g.narrow(1, hidden, hidden)?)?;
            let gg = g.narrow(1, 2 * hidden, hidden)?.tanh()?;
            let go = candle_nn::ops::sigmoid(&g.narrow(1, 3 * hidden, hidden)?)?;
            c = ((gf * &c)? + (gi * gg)?)?;
            h = (go * c.tanh()?)?;
            outs.push(h.clone());
        }
        let seq = Tensor::stack(&outs, 0)?.reshape((t * b, hidden))?;
        let y = self.proj.forward(&seq)?;
        Ok(AimOutput {
            place_logits: self.place_head.forward(&y)?,
            head_logits: self.head_head.forward(&y)?,
            features: self.feat.forward(&y)?,
            state: AimState { h, c },
        })
    }

    /// L_vc and its two cross-entropies: the predictions against the target cells (u32, one
    /// per row) of the VO-integrated pose.
    pub fn loss(
        &self,
        out: &AimOutput,
        place_target: &Tensor,
        head_target: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let ce = |logits: &Tensor, target: &Tensor| -> Result<Tensor> {
            candle_nn::ops::log_softmax(logits, D::Minus1)?
                .gather(&target.unsqueeze(1)?, 1)?
                .mean_all()?
                .neg()
        };
        let place = ce(&out.place_logits, place_target)?;
        let head = ce(&out.head_logits, head_target)?;
        let total = ((&place * self.cfg.place_weight)? + (&head * self.cfg.head_weight)?)?;
        Ok((total, place, head))
    }

    /// The target cells of a VO-integrated pose: the goal (x, z) in the agent's frame and the
    /// yaw since the start.
    pub fn targets(&self, goal_xz: (f32, f32), yaw: f32) -> (u32, u32) {
        (self.place.cell(goal_xz) as u32, self.head.cell(yaw) as u32)
    }

    /// The zero state of B rows (every row is then reset by its first step).
    pub fn zeros(&self, b: usize, dev: &candle_core::Device) -> Result<AimState> {
        let z = Tensor::zeros((b, self.cfg.hidden), candle_core::DType::F32, dev)?;
        Ok(AimState { h: z.clone(), c: z })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::nn::init::SeededVarMap;
    use crate::policy::net::NO_ACTION;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// A tiny AIM for tests (16 hidden, F_a of 3, 16 place and 6 head-direction cells).
    pub(crate) fn tiny_config() -> AimConfig {
        AimConfig {
            hidden: 16,
            action_embedding: 4,
            collision_embedding: 2,
            features: 3,
            cells: CellsConfig {
                place_per_axis: 4,
                place_extent_m: 5.0,
                place_sigma_m: 1.0,
                head_cells: 6,
                head_kappa: 5.0,
            },
            ..AimConfig::default()
        }
    }

    fn tiny(vm: &VarMap) -> AimNet {
        let cfg = tiny_config();
        let vb = VarBuilder::from_backend(
            Box::new(SeededVarMap::new(vm.clone(), 9)),
            DType::F32,
            Device::Cpu,
        );
        AimNet::new(vb, &cfg).unwrap()
    }

    /// T x B inputs with resets at `resets` (time-major), start codes of random goals.
    fn inputs(net: &AimNet, t: usize, b: usize, resets: &[f32]) -> [Tensor; 4] {
        let dev = Device::Cpu;
        let prev: Vec<u32> = (0..t * b).map(|i| ((i * 7 + 3) % 5) as u32).collect();
        let coll: Vec<u32> = (0..t * b).map(|i| (i % 3 == 0) as u32).collect();
        let mut place = vec![];
        for i in 0..t * b {
            place.extend(net.place.code((i as f32 * 0.7 - 3.0, 2.0 - i as f32 * 0.3)));
        }
        [
            Tensor::from_vec(prev, t * b, &dev).unwrap(),
            Tensor::from_vec(coll, t * b, &dev).unwrap(),
            Tensor::from_vec(resets.to_vec(), (t, b), &dev).unwrap(),
            Tensor::from_vec(place, (t * b, net.place.len()), &dev).unwrap(),
        ]
    }

    #[test]
    fn a_sequence_equals_its_steps_one_at_a_time_resets_included() {
        let vm = VarMap::new();
        let net = tiny(&vm);
        let (t, b) = (5, 2);
        let resets = [1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0];
        let [prev, coll, rs, place] = inputs(&net, t, b, &resets);
        let s0 = net.zeros(b, &Device::Cpu).unwrap();
        let whole = net
            .forward(
                &AimInput {
                    prev_action: &prev,
                    collided: &coll,
                    resets: &rs,
                    start_place: &place,
                },
                &s0,
            )
            .unwrap();
        let mut state = s0;
        let mut feats = vec![];
        for s in 0..t {
            let rows = |x: &Tensor| x.narrow(0, s * b, b).unwrap();
            let out = net
                .forward(
                    &AimInput {
                        prev_action: &rows(&prev),
                        collided: &rows(&coll),
                        resets: &rs.narrow(0, s, 1).unwrap(),
                        start_place: &rows(&place),
                    },
                    &state,
                )
                .unwrap();
            feats.push(out.features);
            state = out.state;
        }
        let stepped = Tensor::cat(&feats, 0).unwrap();
        let diff = crate::ops::max_abs_diff(&whole.features, &stepped);
        assert!(diff < 1e-5, "{diff}");
    }

    #[test]
    fn a_reset_forgets_the_past() {
        // Row 0's episode restarts at step 2 with the same start code as row 1's, which starts
        // there: from then on both rows, fed the same inputs, agree whatever came before.
        let vm = VarMap::new();
        let net = tiny(&vm);
        let (t, b) = (4, 2);
        let resets = [1.0f32, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0];
        let dev = Device::Cpu;
        let prev = Tensor::from_vec(vec![4u32, 4, 0, 4, 1, 1, 2, 2], t * b, &dev).unwrap();
        let coll = Tensor::from_vec(vec![0u32, 0, 1, 0, 0, 0, 1, 1], t * b, &dev).unwrap();
        let rs = Tensor::from_vec(resets.to_vec(), (t, b), &dev).unwrap();
        let code = net.place.code((1.0, -2.0));
        let place: Vec<f32> = (0..t * b).flat_map(|_| code.clone()).collect();
        let place = Tensor::from_vec(place, (t * b, net.place.len()), &dev).unwrap();
        let out = net
            .forward(
                &AimInput {
                    prev_action: &prev,
                    collided: &coll,
                    resets: &rs,
                    start_place: &place,
                },
                &net.zeros(b, &dev).unwrap(),
            )
            .unwrap();
        let f = out.features.to_vec2::<f32>().unwrap();
        for s in 2..t {
            for (x, y) in f[s * b].iter().zip(&f[s * b + 1]) {
                assert!((x - y).abs() < 1e-6, "step {s}");
            }
        }
        assert!((f[2][0] - f[0][0]).abs() > 1e-6 || (f[2][1] - f[0][1]).abs() > 1e-6);
    }

    #[test]
    fn l_vc_learns_to_integrate_actions_into_the_head_direction() {
        // The head direction after a run of turns is the sum of the turns: the AIM learns it
        // from the actions alone (the cells of the integrated yaw as targets).
        let vm = VarMap::new();
        let net = tiny(&vm);
        let dev = Device::Cpu;
        let (t, b) = (8, 16);
        let mut rng = sim::rng::Rng::new(4);
        let mut prev = vec![0u32; t * b];
        let mut head = vec![0u32; t * b];
        let mut place_t = vec![0u32; t * b];
        for e in 0..b {
            let mut yaw = 0.0f32;
            for s in 0..t {
                let a = if s == 0 {
                    NO_ACTION
                } else {
                    2 + rng.below(2) as u32
                };
                if a == 2 {
                    yaw += 0.5;
                } else if a == 3 {
                    yaw -= 0.5;
                }
                prev[s * b + e] = a;
                head[s * b + e] = net.head.cell(sim::agent::wrap_angle(yaw)) as u32;
                place_t[s * b + e] = net.place.cell((0.0, 0.0)) as u32;
            }
        }
        let mut resets = vec![0f32; t * b];
        resets[..b].fill(1.0);
        let prev = Tensor::from_vec(prev, t * b, &dev).unwrap();
        let coll = Tensor::zeros(t * b, DType::U32, &dev).unwrap();
        let rs = Tensor::from_vec(resets, (t, b), &dev).unwrap();
        let code = net.place.code((0.0, 0.0));
        let place: Vec<f32> = (0..t * b).flat_map(|_| code.clone()).collect();
        let place = Tensor::from_vec(place, (t * b, net.place.len()), &dev).unwrap();
        let head = Tensor::from_vec(head, t * b, &dev).unwrap();
        let place_t = Tensor::from_vec(place_t, t * b, &dev).unwrap();
        let mut opt = crate::vo::optim::Optimizer::new(
            crate::vo::optim::OptimizerKind::Adam,
            crate::nn::io::named_vars(&vm),
        )
        .unwrap();
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..150 {
            let out = net
                .forward(
                    &AimInput {
                        prev_action: &prev,
                        collided: &coll,
                        resets: &rs,
                        start_place: &place,
                    },
                    &net.zeros(b, &dev).unwrap(),
                )
                .unwrap();
            let (total, _, h) = net.loss(&out, &place_t, &head).unwrap();
            let h = h.to_scalar::<f32>().unwrap();
            first.get_or_insert(h);
            last = h;
            opt.step(&total.backward().unwrap(), 2e-2).unwrap();
        }
        let first = first.unwrap();
        assert!(last < 0.3 * first, "head-direction CE {first} -> {last}");
    }
}
