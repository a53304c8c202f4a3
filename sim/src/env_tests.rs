//! `env`'s tests.

use super::*;
use crate::nav::ShortestPathFollower;
use crate::scene::apartment::{split_scene, Split};
use crate::task::episode::{sample_episodes, EpisodeRules};

fn assets() -> Arc<SceneAssets> {
    Arc::new(
        SceneAssets::new(
            split_scene(Split::Val, 1).unwrap(),
            AgentBody::default(),
            RenderOptions::default(),
        )
        .unwrap(),
    )
}

fn small() -> EnvConfig {
    EnvConfig {
        camera: CameraSpec::new(32, 24),
        actuation: ActuationNoise::noiseless(),
        ..Default::default()
    }
}

#[test]
fn noiseless_expert_succeeds_and_the_static_pointgoal_never_changes() {
    let a = assets();
    let eps = sample_episodes(
        &a.grid,
        "val/1",
        3,
        &EpisodeRules::default(),
        &mut Rng::new(5),
    )
    .unwrap();
    let expert = ShortestPathFollower::default();
    for ep in &eps {
        let mut env = NavEnv::new(a.clone(), small(), ep, 1).unwrap();
        let goal0 = env.proprio().pointgoal;
        assert!(
            (goal0[0] - (env.goal - env.true_state().position).length()).abs() < 1e-3,
            "rho is the start distance"
        );
        assert_eq!(
            env.oracle_pointgoal_with_gps_compass(),
            goal0,
            "at the start the oracle equals the static goal"
        );
        let mut last = None;
        while !env.is_done() {
            let act = expert.next_action(env.geodesic_field(), &a.world, &env.true_state());
            last = Some(env.step(act));
            assert_eq!(
                env.proprio().pointgoal,
                goal0,
                "the static pointgoal is given once"
            );
            assert_eq!(env.proprio().prev_action, Some(act));
        }
        let m = last.unwrap().metrics.unwrap();
        assert!(m.success, "episode {}: {m:?}", ep.episode_id);
        assert!(
            m.spl > 0.6 && m.spl <= 1.0,
            "episode {}: spl {}",
            ep.episode_id,
            m.spl
        );
    }
}

#[test]
fn stop_terminates_and_the_step_limit_truncates() {
    let a = assets();
    let ep = &sample_episodes(
        &a.grid,
        "val/1",
        1,
        &EpisodeRules::default(),
        &mut Rng::new(4),
    )
    .unwrap()[0];
    let limited = EnvConfig {
        max_steps: 3,
        ..small()
    };
    let mut env = NavEnv::new(a.clone(), limited.clone(), ep, 1).unwrap();
    for _ in 0..2 {
        let o = env.step(Action::TurnLeft);
        assert!(!o.done() && !o.terminated && !o.truncated && o.metrics.is_none());
    }
    let o = env.step(Action::TurnLeft);
    assert!(o.truncated && !o.terminated && o.done(), "{o:?}");
    assert!(o.metrics.is_some() && env.is_done());

    // A Stop on the last allowed step is a stop, not a cut-off.
    let mut env = NavEnv::new(a.clone(), limited, ep, 1).unwrap();
    env.step(Action::TurnLeft);
    env.step(Action::TurnLeft);
    let o = env.step(Action::Stop);
    assert!(o.terminated && !o.truncated, "{o:?}");
    let mut env = NavEnv::new(a, small(), ep, 1).unwrap();
    let o = env.step(Action::Stop);
    assert!(o.terminated && !o.truncated && o.metrics.is_some(), "{o:?}");
}

#[test]
fn walking_into_a_wall_stops_at_contact_and_sets_the_collision_flag() {
    let a = assets();
    let ep = &sample_episodes(
        &a.grid,
        "val/1",
        1,
        &EpisodeRules::default(),
        &mut Rng::new(9),
    )
    .unwrap()[0];
    let mut env = NavEnv::new(a.clone(), small(), ep, 1).unwrap();
    let mut collided_at = None;
    for k in 0..200 {
        let before = env.true_state();
        env.step(Action::MoveForward);
        if env.proprio().collided {
            let moved = env.true_state().position - before.position;
            // No sliding: any motion is along the heading, never sideways.
            assert!(
                moved.dot(before.right()).abs() < 1e-4,
                "slid sideways by {moved}"
            );
            assert!(moved.length() < 0.25 - 1e-4, "a collided step is cut short");
            assert!(
                a.world.is_free(env.true_state().position),
                "stopped out of contact"
            );
            collided_at = Some(k);
            break;
        }
    }
    assert!(
        collided_at.is_some(),
        "200 steps forward in an apartment meet a wall"
    );
}

#[test]
fn batch_env_renders_each_env_as_its_renderer_does() {
    let a = assets();
    let eps = sample_episodes(
        &a.grid,
        "val/1",
        3,
        &EpisodeRules::default(),
        &mut Rng::new(2),
    )
    .unwrap();
    let envs: Vec<NavEnv> = eps
        .iter()
        .map(|e| NavEnv::new(a.clone(), small(), e, 3).unwrap())
        .collect();
    let mut b = BatchEnv::new(envs);
    b.step(&[Action::TurnLeft, Action::MoveForward, Action::TurnRight]);
    let px = 32 * 24;
    for (i, e) in b.envs.iter().enumerate() {
        let cam = CameraSpec::new(32, 24);
        let f = a.renderer.render(&cam, &cam.pose_of(&e.true_state()));
        assert_eq!(&b.rgb[i * px * 3..(i + 1) * px * 3], &f.rgb[..]);
        assert_eq!(&b.depth_m[i * px..(i + 1) * px], &f.depth_m[..]);
    }
}

#[test]
fn an_extra_view_renders_the_same_pose_with_its_own_camera() {
    let a = assets();
    let eps = sample_episodes(
        &a.grid,
        "val/1",
        3,
        &EpisodeRules::default(),
        &mut Rng::new(4),
    )
    .unwrap();
    let envs: Vec<NavEnv> = eps
        .iter()
        .map(|e| NavEnv::new(a.clone(), small(), e, 5).unwrap())
        .collect();
    let mut extra = CameraSpec::new(16, 16);
    extra.hfov_deg = 90.0;
    let mut b = BatchEnv::new(envs).with_views(vec![extra.clone()]);
    let check = |b: &BatchEnv| {
        let px = 16 * 16;
        for (i, e) in b.envs.iter().enumerate() {
            let f = a.renderer.render(&extra, &extra.pose_of(&e.true_state()));
            let v = &b.views[0];
            assert_eq!(&v.rgb[i * px * 3..(i + 1) * px * 3], &f.rgb[..]);
            assert_eq!(&v.depth_m[i * px..(i + 1) * px], &f.depth_m[..]);
        }
    };
    check(&b);
    b.step(&[Action::TurnLeft, Action::MoveForward, Action::TurnRight]);
    check(&b);
    let fresh = NavEnv::new(a.clone(), small(), &eps[0], 9).unwrap();
    b.replace(1, fresh);
    check(&b);
}
