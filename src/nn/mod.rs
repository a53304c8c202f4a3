//! Network building blocks shared by the learned parts of the system: convolution, group norm and
//! linear layers ([`layers`]), parameters initialised from the project's seeded RNG ([`init`]) and read and written as safetensors ([`io`]), and the ResNet18 with GroupNorm trunk ([`resnet`]) that CP-Net
//! encodes frame pairs with and the policy's depth encoder reuses.
//!
//! Every conv, norm, pool and residual join goes through `crate::ops`, whose one switch picks the
//! fast CPU kernels or plain candle.

pub mod init;
pub mod io;
pub mod layers;
pub mod resnet;
