//! Tests of the policy network.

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
    (seeded(&cfg, 5).1, cfg)
}

/// The network of `cfg` with its parameters (seeded initialisation).
fn seeded(cfg: &PolicyConfig, seed: u64) -> (VarMap, PolicyNet) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_backend(
        Box::new(SeededVarMap::new(vm.clone(), seed)),
        DType::F32,
        Device::Cpu,
    );
    (vm, PolicyNet::new(vb, cfg).unwrap())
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

/// The input of depth, goal, previous action and resets alone (no collision bit, no AIM).
fn plain<'a>(d: &'a Tensor, g: &'a Tensor, p: &'a Tensor, r: &'a Tensor) -> PolicyInput<'a> {
    PolicyInput {
        depth: d,
        goal: g,
        prev_action: p,
        resets: r,
        collided: None,
        aim: None,
    }
}

fn close(a: &Tensor, b: &Tensor) -> f32 {
    crate::ops::max_abs_diff(a, b)
}

#[test]
fn outputs_have_the_rollout_shapes() {
    let (net, cfg) = tiny();
    let (d, g, p, r) = inputs(3, 2, vec![0.0; 6]);
    let x = plain(&d, &g, &p, &r);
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
        let x = plain(&d, &g, &p, &r);
        let whole = net.forward(&x, &s0).unwrap();
        let mut s = s0.clone();
        for k in 0..t {
            let rows = |v: &Tensor| v.narrow(0, k * b, b).unwrap();
            let (dk, gk, pk) = (rows(&d), rows(&g), rows(&p));
            let rk = r.narrow(0, k, 1).unwrap();
            let xk = plain(&dk, &gk, &pk, &rk);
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
        let x = plain(&d, &g, &p, r);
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
    let cfg = tiny().1;
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("old.safetensors");
    let (old_vm, old_net) = seeded(&cfg, 5);
    old_vm.save(&file).unwrap();
    let new_cfg = PolicyConfig {
        collision_input: true,
        ..cfg.clone()
    };
    let (vm, net) = seeded(&new_cfg, 9);
    let fresh =
        crate::nn::io::load_into_widening(&vm, &file, "test", &[COLLISION_VECTOR], &Device::Cpu)
            .unwrap();
    assert_eq!(fresh, vec![COLLISION_VECTOR.to_string()]);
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
    let loaded = net.forward(&x(Some(&coll)), &s).unwrap().logits;
    assert!(close(&before, &loaded) < 1e-6, "neutral at first");
    assert!(net.forward(&x(None), &s).is_err(), "collided is required");
    vm.data().lock().unwrap()[COLLISION_VECTOR]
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
        let (vm, net) = seeded(&cfg, 5);
        let (t, b) = (3, 2);
        let (d, g, p, r) = inputs(t, b, vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        let a = net.aim.as_ref().unwrap();
        let collided = Tensor::from_vec(vec![0u32, 1, 0, 0, 1, 0], t * b, &Device::Cpu).unwrap();
        let mut place = vec![];
        for i in 0..t * b {
            place.extend(a.place.code((i as f32 - 2.0, 1.0)));
        }
        let start_place = Tensor::from_vec(place, (t * b, a.place.len()), &Device::Cpu).unwrap();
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
