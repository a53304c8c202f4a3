use super::*;
use sim::agent::Action;

/// A run's `[env]` reaches the environments it trains in: with run 13's config
/// (`path_penalty_per_m = 0.5`, success within 0.2 m), a step forward pays 0.5 per metre
/// moved less than the same step, same seed, under habitat's reward.
#[test]
fn the_configs_env_settings_reach_the_training_environments() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg = TrainPolicyConfig::load(&root.join("configs/policy/oracle-cpu-path2.toml")).unwrap();
    let mut with = env_config(&cfg);
    assert_eq!(with.success_distance_m, 0.2);
    assert_eq!(with.path_penalty_per_m, 0.5);
    assert_eq!(
        (with.camera.width, with.camera.height),
        (cfg.net.depth_width, cfg.net.depth_height)
    );
    with.camera = CameraSpec::new(16, 12);
    let without = EnvConfig {
        path_penalty_per_m: 0.0,
        ..with.clone()
    };
    let eps = split_episodes(Split::Val, 1, 3, Some(1)).unwrap();
    let set = EpisodeSet::new(eps, false, "val").unwrap();
    let walk = |config: EnvConfig| {
        let sensors = Sensors::new("none".parse().unwrap(), None).unwrap();
        let mut envs = Envs::new(&set, config, 1, 5, None, sensors).unwrap();
        let mut out = vec![];
        for _ in 0..4 {
            let before = envs.batch.envs[0].true_state().position;
            let r = envs.step(&[Action::MoveForward]).unwrap()[0]
                .unwrap()
                .reward;
            let moved = (envs.batch.envs[0].true_state().position - before).length();
            out.push((r, moved));
        }
        out
    };
    let (a, b) = (walk(with), walk(without));
    let mut walked = 0.0;
    for ((r_with, moved), (r_without, moved_without)) in a.into_iter().zip(b) {
        assert_eq!(moved, moved_without, "the same seed moves the same");
        assert!((r_without - r_with - 0.5 * moved).abs() < 1e-5);
        walked += moved;
    }
    assert!(
        walked > 0.1,
        "the agent walked {walked} m: nothing was charged"
    );
}

/// `train.collision_lr_scale` reaches the optimiser for the collision vector alone.
#[test]
fn the_collision_vector_gets_its_own_learning_rate_factor() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let path = root.join("configs/policy/oracle-cpu-collision.toml");
    let mut cfg = TrainPolicyConfig::load(&path).unwrap();
    cfg.train.collision_lr_scale = 10.0;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    PolicyNet::new(vb, &cfg.net).unwrap();
    let opt = optimizer(&cfg, &vm).unwrap();
    let name = crate::policy::net::COLLISION_VECTOR;
    assert_eq!(opt.lr_scale(name), Some(10.0));
    assert_eq!(opt.lr_scale("prev_action.weight"), Some(1.0));
    let scaled = named_vars(&vm)
        .iter()
        .filter(|(n, _)| opt.lr_scale(n) != Some(1.0))
        .count();
    assert_eq!(scaled, 1);
    assert_eq!(opt.eps, cfg.train.adam_eps);
}
