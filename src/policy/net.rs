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

/// The name of the collision vector (`net.collision_input`) in the network's weights.
pub const COLLISION_VECTOR: &str = "prev_collision";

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
                COLLISION_VECTOR,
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
        // The few-rows product in a rollout step (`ops::linear`); candle's Linear otherwise.
        ops::linear(
            &y.flatten_from(1)?,
            self.visual.weight(),
            self.visual.bias(),
        )?
        .relu()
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
        self.forward_with(x, state, Detach::default())
    }

    /// As [`forward`](Self::forward), with parts of the graph cut (see [`Detach`]).
    pub fn forward_with(
        &self,
        x: &PolicyInput,
        state: &RecurrentState,
        detach: Detach,
    ) -> Result<PolicyOutput> {
        let (t, b) = x.resets.dims2()?;
        let visual = self.visual_features(x.depth)?;
        let visual = if detach.visual {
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
        let critic_in = if detach.critic_input {
            seq.detach()
        } else {
            seq.clone()
        };
        let values = self.critic.forward(&critic_in)?.squeeze(D::Minus1)?;
        Ok(PolicyOutput {
            logits,
            values,
            state: out_state,
            aim,
        })
    }
}

/// Where [`PolicyNet::forward_with`] cuts the graph, so that parameters before the cut get no
/// gradient from what is after it.
#[derive(Clone, Copy, Debug, Default)]
pub struct Detach {
    /// The visual encoder's output (F_v): the encoder gets no gradient.
    pub visual: bool,
    /// The LSTM's output where the critic head reads it: the value loss trains the head alone.
    pub critic_input: bool,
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
mod tests;
