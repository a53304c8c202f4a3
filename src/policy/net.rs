//! The policy network. Shapes are time-major: a rollout of T steps of B environments enters as
//! T x B rows, in `t * B + b` order. Sizes follow the paper and habitat-baselines
//! (`docs/reference.md#policy`): depth average-pooled by 2, ResNet18-GN (base width 32, groups
//! width / 2), a compression conv to about 2048 features, FC 512 + ReLU; goal
//! [rho, cos phi, sin phi] -> 32; previous action -> 32; LSTM 2 x 512; actor 4, critic 1.

use crate::aim::{AimConfig, AimInput, AimNet, AimOutput, AimState};
use crate::nn::layers::{conv_norm, linear, Conv, Norm};
use crate::nn::resnet::{Groups, ResNet18Gn, ResNetConfig};
use crate::ops;
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{Embedding, Linear, Module, VarBuilder};

/// The network's sizes.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Depth image size the encoder sees before its 2x average pooling.
    pub depth_width: usize,
    pub depth_height: usize,
    /// ResNet18-GN base width (32 in habitat) and groups per norm (width / 2 there).
    pub encoder_width: usize,
    pub encoder_groups: usize,
    /// Features after the compression conv (about 2048 in habitat).
    pub compressed_features: usize,
    /// Width of the visual feature F_v.
    pub visual_features: usize,
    /// Width of the goal embedding F_p and of the previous-action embedding.
    pub goal_features: usize,
    pub action_features: usize,
    /// Width of the AIM's feature F_a fed to the LSTM (0: no AIM).
    pub aim_features: usize,
    pub hidden: usize,
    pub layers: usize,
    /// Whether the policy reads the collision bit of its previous step: a learned vector
    /// (`action_features` wide, zero at initialisation) added to the previous-action
    /// embedding where that step collided. The agent is given that bit (beside RGB-D and its
    /// previous action); zero at initialisation, weights trained without it load unchanged in
    /// function.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub collision_input: bool,
    /// The action integration model whose F_a the LSTM reads (`aim_features` wide).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aim: Option<AimConfig>,
}

impl Default for PolicyConfig {
    /// The paper's sizes (341 x 192 depth).
    fn default() -> Self {
        Self {
            depth_width: 341,
            depth_height: 192,
            encoder_width: 32,
            encoder_groups: 16,
            compressed_features: 2048,
            visual_features: 512,
            goal_features: 32,
            action_features: 32,
            aim_features: 0,
            hidden: 512,
            layers: 2,
            collision_input: false,
            aim: None,
        }
    }
}

/// Actions the actor chooses from (Stop, MoveForward, TurnLeft, TurnRight).
pub const ACTIONS: usize = 4;
/// The previous-action embedding has one more entry: "no action yet" at an episode's start.
pub const NO_ACTION: u32 = ACTIONS as u32;

/// One batch of T x B observations.
pub struct PolicyInput<'a> {
    /// (T * B, 1, depth_height, depth_width), metres.
    pub depth: &'a Tensor,
    /// (T * B, 3): the goal as [rho, cos phi, sin phi].
    pub goal: &'a Tensor,
    /// (T * B,) u32 action ids of the previous step; [`NO_ACTION`] at an episode's start.
    pub prev_action: &'a Tensor,
    /// (T, B) f32: 1 where the LSTM state is reset before the step (an episode starts).
    pub resets: &'a Tensor,
    /// (T * B,) u32: 1 where the previous step collided (0 at an episode's start); needed
    /// where the policy reads collisions ([`PolicyNet::reads_collisions`]).
    pub collided: Option<&'a Tensor>,
    /// The AIM's inputs beside the previous action and the collision bit, when the config
    /// has an AIM.
    pub aim: Option<AimInputs<'a>>,
}

/// What the AIM reads besides the previous action and the collision bit (time-major rows as
/// the policy's).
#[derive(Clone, Copy)]
pub struct AimInputs<'a> {
    /// (T * B, place cells) f32: the place code of each row's episode start (the static
    /// start-relative goal), read where an episode starts.
    pub start_place: &'a Tensor,
}

/// The LSTM's state per layer: h and c, each (B, hidden).
#[derive(Clone, Debug)]
pub struct RecurrentState {
    pub h: Vec<Tensor>,
    pub c: Vec<Tensor>,
    /// The AIM's state, when the policy has an AIM.
    pub aim: Option<AimState>,
}

impl RecurrentState {
    /// The same function applied to every layer's h and c (and the AIM's).
    pub fn map(&self, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Self> {
        Ok(Self {
            h: self.h.iter().map(&f).collect::<Result<_>>()?,
            c: self.c.iter().map(&f).collect::<Result<_>>()?,
            aim: match &self.aim {
                Some(a) => Some(AimState {
                    h: f(&a.h)?,
                    c: f(&a.c)?,
                }),
                None => None,
            },
        })
    }

    /// The rows (environments) `idx` (u32) only.
    pub fn select(&self, idx: &Tensor) -> Result<Self> {
        self.map(|t| t.index_select(idx, 0))
    }

    /// The state cut from the graph (a rollout's carried state is not backpropagated through).
    pub fn detach(&self) -> Self {
        Self {
            h: self.h.iter().map(|t| t.detach()).collect(),
            c: self.c.iter().map(|t| t.detach()).collect(),
            aim: self.aim.as_ref().map(AimState::detach),
        }
    }

    pub fn zeros(cfg: &PolicyConfig, batch: usize, dev: &Device) -> Result<Self> {
        let z = Tensor::zeros((batch, cfg.hidden), DType::F32, dev)?;
        let aim = match &cfg.aim {
            Some(a) => {
                let z = Tensor::zeros((batch, a.hidden), DType::F32, dev)?;
                Some(AimState { h: z.clone(), c: z })
            }
            None => None,
        };
        Ok(Self {
            h: vec![z.clone(); cfg.layers],
            c: vec![z; cfg.layers],
            aim,
        })
    }
}

/// Action logits (T, B, 4), values (T, B) and the state after the last step.
pub struct PolicyOutput {
    pub logits: Tensor,
    pub values: Tensor,
    pub state: RecurrentState,
    /// The AIM's predictions (for L_vc), when the policy has an AIM.
    pub aim: Option<AimOutput>,
}

/// One LSTM layer's weights, as `ops::lstm_sequence` takes them (gates i, f, g, o).
struct LstmLayer {
    /// (4 * hidden, input).
    w_ih: Tensor,
    /// (4 * hidden, hidden).
    w_hh: Tensor,
    /// (4 * hidden,).
    bias: Tensor,
}

pub struct PolicyNet {
    pub cfg: PolicyConfig,
    encoder: ResNet18Gn,
    compress: Conv,
    compress_norm: Norm,
    visual: Linear,
    goal: Linear,
    action: Embedding,
    /// (action_features,): added to the previous-action embedding where that step collided.
    collision: Option<Tensor>,
    lstm: Vec<LstmLayer>,
    actor: Linear,
    critic: Linear,
    pub aim: Option<AimNet>,
}

impl PolicyNet {
    pub fn new(vb: VarBuilder, cfg: &PolicyConfig) -> Result<Self> {
        let enc_cfg = ResNetConfig {
            in_channels: 1,
            width: cfg.encoder_width,
            groups: Groups::Count(cfg.encoder_groups),
        };
        let encoder = ResNet18Gn::new(vb.pp("visual.encoder"), &enc_cfg)?;
        // The encoder's output grid, from a probe of the configured size.
        let probe = Tensor::zeros(
            (1, 1, cfg.depth_height / 2, cfg.depth_width / 2),
            DType::F32,
            vb.device(),
        )?;
        let grid = encoder.forward(&probe)?;
        let (_, c, gh, gw) = grid.dims4()?;
        let channels = (cfg.compressed_features as f64 / (gh * gw) as f64)
            .round()
            .max(1.0) as usize;
        let compress = Conv::new(vb.pp("visual.compress"), c, channels, 3, 1, false)?;
        let compress_norm = Norm::new(vb.pp("visual.compress_norm"), channels, 1)?;
        let visual = linear(vb.pp("visual.fc"), channels * gh * gw, cfg.visual_features)?;
        let goal = linear(vb.pp("goal"), 3, cfg.goal_features)?;
        let action = candle_nn::embedding(ACTIONS + 1, cfg.action_features, vb.pp("prev_action"))?;
        let collision = if cfg.collision_input {
            Some(vb.get_with_hints(
                cfg.action_features,
                "prev_collision",
                candle_nn::Init::Const(0.0),
            )?)
        } else {
            None
        };
        let aim = match &cfg.aim {
            Some(a) => {
                if a.features != cfg.aim_features {
                    candle_core::bail!(
                        "aim.features = {} but aim_features = {}: they must agree",
                        a.features,
                        cfg.aim_features
                    );
                }
                Some(AimNet::new(vb.pp("aim"), a)?)
            }
            None if cfg.aim_features != 0 => {
                candle_core::bail!(
                    "aim_features = {} needs an [net.aim] section",
                    cfg.aim_features
                )
            }
            None => None,
        };
        let mut lstm = vec![];
        let mut input =
            cfg.visual_features + cfg.goal_features + cfg.action_features + cfg.aim_features;
        for l in 0..cfg.layers {
            let v = vb.pp(format!("lstm.{l}"));
            // PyTorch's LSTM initialisation: uniform in +-1/sqrt(hidden).
            let k = 1.0 / (cfg.hidden as f64).sqrt();
            let init = candle_nn::Init::Uniform { lo: -k, up: k };
            lstm.push(LstmLayer {
                w_ih: v.get_with_hints((4 * cfg.hidden, input), "w_ih", init)?,
                w_hh: v.get_with_hints((4 * cfg.hidden, cfg.hidden), "w_hh", init)?,
                bias: v.get_with_hints(4 * cfg.hidden, "bias", init)?,
            });
            input = cfg.hidden;
        }
        Ok(Self {
            cfg: cfg.clone(),
            encoder,
            compress,
            compress_norm,
            visual,
            goal,
            action,
            collision,
            lstm,
            actor: linear(vb.pp("actor"), cfg.hidden, ACTIONS)?,
            critic: linear(vb.pp("critic"), cfg.hidden, 1)?,
            aim,
        })
    }

    /// The visual feature F_v of (N, 1, H, W) depth.
    pub fn visual_features(&self, depth: &Tensor) -> Result<Tensor> {
        let x = depth.avg_pool2d(2)?;
        let y = self.encoder.forward(&x)?;
        let y = conv_norm(&self.compress, &self.compress_norm, &y, true)?;
        self.visual.forward(&y.flatten_from(1)?)?.relu()
    }

    /// Whether [`PolicyInput::collided`] must be given: the AIM or `collision_input` reads it.
    pub fn reads_collisions(&self) -> bool {
        self.aim.is_some() || self.collision.is_some()
    }

    /// The previous-action feature: its embedding, plus the collision vector where that step
    /// collided.
    fn previous_action(&self, x: &PolicyInput) -> Result<Tensor> {
        let emb = self.action.forward(x.prev_action)?;
        match (&self.collision, x.collided) {
            (None, _) => Ok(emb),
            (Some(w), Some(c)) => {
                let c = c.to_dtype(emb.dtype())?.unsqueeze(1)?;
                emb + c.broadcast_mul(&w.unsqueeze(0)?)?
            }
            (Some(_), None) => candle_core::bail!("a policy with collision_input needs collided"),
        }
    }

    /// Runs T steps of B environments from `state`.
    pub fn forward(&self, x: &PolicyInput, state: &RecurrentState) -> Result<PolicyOutput> {
        self.forward_with(x, state, false)
    }

    /// As [`forward`](Self::forward); `freeze_visual` cuts the visual encoder out of the graph
    /// (its parameters then get no gradient).
    pub fn forward_with(
        &self,
        x: &PolicyInput,
        state: &RecurrentState,
        freeze_visual: bool,
    ) -> Result<PolicyOutput> {
        let (t, b) = x.resets.dims2()?;
        let visual = self.visual_features(x.depth)?;
        let visual = if freeze_visual {
            visual.detach()
        } else {
            visual
        };
        let mut feats = vec![visual, self.goal.forward(x.goal)?, self.previous_action(x)?];
        // The AIM over the same rows, from its part of the state; F_a enters the policy
        // detached unless `aim.joint` (the authors' code: the policy gradient does not reach
        // the AIM, which learns from L_vc alone).
        let aim = match (&self.aim, x.aim, &state.aim) {
            (Some(net), Some(inp), Some(s)) => {
                let collided = x.collided.ok_or_else(|| {
                    candle_core::Error::Msg("a policy with an AIM needs collided".into())
                })?;
                let out = net.forward(
                    &AimInput {
                        prev_action: x.prev_action,
                        collided,
                        resets: x.resets,
                        start_place: inp.start_place,
                    },
                    s,
                )?;
                feats.push(if net.cfg.joint {
                    out.features.clone()
                } else {
                    out.features.detach()
                });
                Some(out)
            }
            (None, None, _) => None,
            (Some(_), _, _) => {
                candle_core::bail!("a policy with an AIM needs its inputs and state")
            }
            (None, Some(_), _) => candle_core::bail!("AIM inputs given to a policy without an AIM"),
        };
        let mut seq = Tensor::cat(&feats, D::Minus1)?.reshape((t, b, ()))?;
        // Row b's state is zeroed before step t where resets[t][b] is 1 (an episode starts):
        // one whole-sequence op per layer, resets inside the rollout included.
        let keep: Vec<bool> = x
            .resets
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .map(|&r| r < 0.5)
            .collect();
        let mut out_state = RecurrentState {
            h: vec![],
            c: vec![],
            aim: aim.as_ref().map(|a| a.state.clone()),
        };
        for (l, layer) in self.lstm.iter().enumerate() {
            let (hs, cs) = ops::lstm_sequence_masked(
                &seq,
                (&state.h[l], &state.c[l]),
                &layer.w_ih,
                &layer.w_hh,
                &layer.bias,
                Some(&keep),
            )?;
            out_state.h.push(hs.get(t - 1)?);
            out_state.c.push(cs.get(t - 1)?);
            seq = hs;
        }
        let logits = self.actor.forward(&seq)?;
        let values = self.critic.forward(&seq)?.squeeze(D::Minus1)?;
        Ok(PolicyOutput {
            logits,
            values,
            state: out_state,
            aim,
        })
    }
}

/// The previous-action ids of a batch (`None`: no action yet).
pub fn action_ids(prev: &[Option<sim::agent::Action>], dev: &Device) -> Result<Tensor> {
    let ids: Vec<u32> = prev
        .iter()
        .map(|a| a.map_or(NO_ACTION, |a| a.id() as u32))
        .collect();
    Tensor::from_vec(ids, prev.len(), dev)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::init::SeededVarMap;
    use candle_nn::VarMap;

    fn tiny() -> (PolicyNet, PolicyConfig) {
        let cfg = PolicyConfig {
            depth_width: 32,
            depth_height: 24,
            encoder_width: 8,
            encoder_groups: 4,
            compressed_features: 64,
            visual_features: 24,
            goal_features: 8,
            action_features: 8,
            aim_features: 0,
            hidden: 16,
            layers: 2,
            collision_input: false,
            aim: None,
        };
        let vb = VarBuilder::from_backend(
            Box::new(SeededVarMap::new(VarMap::new(), 5)),
            DType::F32,
            Device::Cpu,
        );
        (PolicyNet::new(vb, &cfg).unwrap(), cfg)
    }

    /// T x B random observations and the reset mask `resets` (time-major).
    fn inputs(t: usize, b: usize, resets: Vec<f32>) -> (Tensor, Tensor, Tensor, Tensor) {
        let dev = Device::Cpu;
        let depth = Tensor::rand(0.2f32, 5.0, (t * b, 1, 24, 32), &dev).unwrap();
        let goal = Tensor::rand(-1f32, 1.0, (t * b, 3), &dev).unwrap();
        let ids: Vec<u32> = (0..t * b).map(|i| (i % 5) as u32).collect();
        let prev = Tensor::from_vec(ids, t * b, &dev).unwrap();
        let resets = Tensor::from_vec(resets, (t, b), &dev).unwrap();
        (depth, goal, prev, resets)
    }

    fn close(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn outputs_have_the_rollout_shapes() {
        let (net, cfg) = tiny();
        let (d, g, p, r) = inputs(3, 2, vec![0.0; 6]);
        let x = PolicyInput {
            depth: &d,
            goal: &g,
            prev_action: &p,
            resets: &r,
            collided: None,
            aim: None,
        };
        let s = RecurrentState::zeros(&cfg, 2, &Device::Cpu).unwrap();
        let o = net.forward(&x, &s).unwrap();
        assert_eq!(o.logits.dims(), &[3, 2, ACTIONS]);
        assert_eq!(o.values.dims(), &[3, 2]);
        assert_eq!(o.state.h.len(), 2);
        assert_eq!(o.state.h[1].dims(), &[2, 16]);
    }

    /// The rollout unrolled in one call equals stepping it one step at a time with the state
    /// carried between calls, with and without an episode starting inside it.
    #[test]
    fn the_unrolled_lstm_equals_stepping_it_one_step_at_a_time() {
        let (net, cfg) = tiny();
        let (t, b) = (4, 2);
        for resets in [vec![0.0; t * b], vec![0., 0., 0., 0., 0., 1., 0., 0.]] {
            let (d, g, p, r) = inputs(t, b, resets.clone());
            let mut s0 = RecurrentState::zeros(&cfg, b, &Device::Cpu).unwrap();
            s0.h = s0.h.iter().map(|h| (h + 0.3).unwrap()).collect();
            let x = PolicyInput {
                depth: &d,
                goal: &g,
                prev_action: &p,
                resets: &r,
                collided: None,
                aim: None,
            };
            let whole = net.forward(&x, &s0).unwrap();
            let mut s = s0.clone();
            for k in 0..t {
                let rows = |v: &Tensor| v.narrow(0, k * b, b).unwrap();
                let (dk, gk, pk) = (rows(&d), rows(&g), rows(&p));
                let rk = r.narrow(0, k, 1).unwrap();
                let xk = PolicyInput {
                    depth: &dk,
                    goal: &gk,
                    prev_action: &pk,
                    resets: &rk,
                    collided: None,
                    aim: None,
                };
                let o = net.forward(&xk, &s).unwrap();
                assert!(close(&o.logits.get(0).unwrap(), &whole.logits.get(k).unwrap()) < 1e-5);
                assert!(close(&o.values.get(0).unwrap(), &whole.values.get(k).unwrap()) < 1e-5);
                s = o.state;
            }
            for l in 0..cfg.layers {
                assert!(close(&s.h[l], &whole.state.h[l]) < 1e-5);
                assert!(close(&s.c[l], &whole.state.c[l]) < 1e-5);
            }
        }
        // A reset really cuts the past: the stepped state at the reset differs from no reset.
        let (d, g, p, _) = inputs(t, b, vec![0.0; t * b]);
        let r0 = Tensor::zeros((t, b), DType::F32, &Device::Cpu).unwrap();
        let r1 =
            Tensor::from_vec(vec![0f32, 0., 0., 0., 0., 1., 0., 0.], (t, b), &Device::Cpu).unwrap();
        let s = RecurrentState::zeros(&cfg, b, &Device::Cpu).unwrap();
        let run = |r: &Tensor| {
            let x = PolicyInput {
                depth: &d,
                goal: &g,
                prev_action: &p,
                resets: r,
                collided: None,
                aim: None,
            };
            net.forward(&x, &s).unwrap().logits
        };
        let (a, c) = (run(&r0), run(&r1));
        assert!(
            close(&a.get(1).unwrap(), &c.get(1).unwrap()) < 1e-6,
            "before the reset"
        );
        assert!(
            close(&a.get(2).unwrap(), &c.get(2).unwrap()) > 1e-4,
            "after it"
        );
    }

    /// A policy that reads the collision bit, loaded from weights trained without it, computes
    /// what they computed (the collision vector starts at zero) whatever the bits; once that
    /// vector is non-zero, a collided row's outputs change and the others' (before any
    /// collision reaches them through the LSTM) do not. Without `collided` it refuses.
    #[test]
    fn the_collision_input_starts_neutral_and_then_reads_the_bit() {
        let (old, cfg) = tiny();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("old.safetensors");
        let old_vm = VarMap::new();
        let old_net = PolicyNet::new(
            VarBuilder::from_backend(
                Box::new(SeededVarMap::new(old_vm.clone(), 5)),
                DType::F32,
                Device::Cpu,
            ),
            &cfg,
        )
        .unwrap();
        old_vm.save(&file).unwrap();
        let new_cfg = PolicyConfig {
            collision_input: true,
            ..cfg.clone()
        };
        let vm = VarMap::new();
        let net = PolicyNet::new(
            VarBuilder::from_backend(
                Box::new(SeededVarMap::new(vm.clone(), 9)),
                DType::F32,
                Device::Cpu,
            ),
            &new_cfg,
        )
        .unwrap();
        let fresh = crate::nn::io::load_into_widening(
            &vm,
            &file,
            "test",
            &["prev_collision"],
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(fresh, vec!["prev_collision".to_string()]);
        let (t, b) = (3, 2);
        let (d, g, p, r) = inputs(t, b, vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        // Environment 0 collides at step 1 only; environment 1 never.
        let coll = Tensor::from_vec(vec![0u32, 0, 1, 0, 0, 0], t * b, &Device::Cpu).unwrap();
        let x = |c| PolicyInput {
            depth: &d,
            goal: &g,
            prev_action: &p,
            resets: &r,
            collided: c,
            aim: None,
        };
        let s = RecurrentState::zeros(&cfg, b, &Device::Cpu).unwrap();
        let before = old_net.forward(&x(None), &s).unwrap().logits;
        assert!(close(&before, &old.forward(&x(None), &s).unwrap().logits) < 1e-6);
        let loaded = net.forward(&x(Some(&coll)), &s).unwrap().logits;
        assert!(close(&before, &loaded) < 1e-6, "neutral at first");
        assert!(net.forward(&x(None), &s).is_err(), "collided is required");
        vm.data().lock().unwrap()["prev_collision"]
            .set(&Tensor::ones(cfg.action_features, DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let after = net.forward(&x(Some(&coll)), &s).unwrap().logits;
        let at = |l: &Tensor, t: usize, b: usize| l.get(t).unwrap().get(b).unwrap();
        assert!(
            close(&at(&before, 0, 0), &at(&after, 0, 0)) < 1e-6,
            "before it collides"
        );
        assert!(
            close(&at(&before, 1, 0), &at(&after, 1, 0)) > 1e-4,
            "where it collided"
        );
        for t in 0..3 {
            assert!(
                close(&at(&before, t, 1), &at(&after, t, 1)) < 1e-6,
                "never collided"
            );
        }
    }

    /// F_a is detached by default (the AIM learns from L_vc alone); with `aim.joint` the policy's
    /// outputs carry gradient into every AIM parameter that shapes F_a.
    #[test]
    fn the_policy_gradient_reaches_the_aim_only_when_joint() {
        for joint in [false, true] {
            let aim = AimConfig {
                joint,
                ..crate::aim::net::tests::tiny_config()
            };
            let cfg = PolicyConfig {
                aim_features: 3,
                aim: Some(aim),
                ..tiny().1
            };
            let vm = VarMap::new();
            let vb = VarBuilder::from_backend(
                Box::new(SeededVarMap::new(vm.clone(), 5)),
                DType::F32,
                Device::Cpu,
            );
            let net = PolicyNet::new(vb, &cfg).unwrap();
            let (t, b) = (3, 2);
            let (d, g, p, r) = inputs(t, b, vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
            let a = net.aim.as_ref().unwrap();
            let collided =
                Tensor::from_vec(vec![0u32, 1, 0, 0, 1, 0], t * b, &Device::Cpu).unwrap();
            let mut place = vec![];
            for i in 0..t * b {
                place.extend(a.place.code((i as f32 - 2.0, 1.0)));
            }
            let start_place =
                Tensor::from_vec(place, (t * b, a.place.len()), &Device::Cpu).unwrap();
            let x = PolicyInput {
                depth: &d,
                goal: &g,
                prev_action: &p,
                resets: &r,
                collided: Some(&collided),
                aim: Some(AimInputs {
                    start_place: &start_place,
                }),
            };
            let s = RecurrentState::zeros(&cfg, b, &Device::Cpu).unwrap();
            let o = net.forward(&x, &s).unwrap();
            let loss = (o.logits.sum_all().unwrap() + o.values.sum_all().unwrap()).unwrap();
            let grads = loss.backward().unwrap();
            let data = vm.data().lock().unwrap();
            let mut aim_vars = 0;
            let mut reached = 0;
            for (name, var) in data.iter().filter(|(n, _)| n.starts_with("aim.")) {
                aim_vars += 1;
                let g = grads
                    .get(var.as_tensor())
                    .map(|g| {
                        g.abs()
                            .unwrap()
                            .sum_all()
                            .unwrap()
                            .to_scalar::<f32>()
                            .unwrap()
                    })
                    .unwrap_or(0.0);
                if g > 0.0 {
                    reached += 1;
                } else if joint {
                    eprintln!("{name}: no gradient");
                }
            }
            assert!(aim_vars > 0);
            if joint {
                assert!(reached > 0, "joint: the policy gradient reaches the AIM");
            } else {
                assert_eq!(reached, 0, "detached: no policy gradient in the AIM");
            }
            // The policy's own parameters get gradient either way.
            let goal = data
                .get("goal.weight")
                .map(|v| grads.get(v.as_tensor()).is_some());
            assert_eq!(goal, Some(true));
        }
    }
}
