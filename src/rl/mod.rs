//! The learning side of stage II, apart from any network's definition: advantage estimation
//! ([`gae`]), the recurrent minibatches ([`minibatch`]), the PPO objective ([`ppo_loss`]), the
//! rollout storage ([`storage`]), DAgger's aggregated dataset ([`replay`]), the update on one rollout ([`update`]) and the runner that
//! steps the environments and checkpoints the run ([`runner`]), kept apart as rsl_rl and cleanrl
//! keep algorithm, storage and runner apart.

mod actors;
pub mod dist;
mod envs;
pub mod gae;
pub mod minibatch;
pub mod ppo_loss;
pub mod replay;
pub mod run_folder;
pub mod runner;
pub mod storage;
pub mod update;
