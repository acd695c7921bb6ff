//! The behaviour-cloning head of the paper's real-robot experiments (R3M lineage): BatchNorm1d
//! over [encoder features ‖ normalised proprioception] → Linear → ReLU → Linear → ReLU →
//! Linear, a Gaussian with a learned, state-independent log-std. Trained by negative
//! log-likelihood; at run time the action is the mean.
//!
//! Works in normalised action space; the bundle owns the statistics that undo it.

use std::path::Path;

use tch::nn::{self, VarStore};
use tch::{Device, Kind, Tensor};

use super::{tensors, PolicyError};
use crate::weights;

/// The sizes that fix a head's tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeadDims {
    pub feature_dim: usize,
    pub proprio_dim: usize,
    pub hidden_dim: usize,
    pub action_dim: usize,
}

impl HeadDims {
    pub fn input_dim(&self) -> usize {
        self.feature_dim + self.proprio_dim
    }
}

pub struct Head {
    vs: VarStore,
    bn: nn::BatchNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    fc3: nn::Linear,
    log_std: Tensor,
    dims: HeadDims,
}

impl Head {
    /// A freshly initialised head: PyTorch's defaults for the linear layers, BatchNorm with unit
    /// scale, log-std 0.
    pub fn new(dims: HeadDims, device: Device) -> Head {
        let vs = VarStore::new(device);
        let root = vs.root();
        let bn_config = nn::BatchNormConfig { ws_init: nn::Init::Const(1.0), ..Default::default() };
        let (i, h, a) = (dims.input_dim() as i64, dims.hidden_dim as i64, dims.action_dim as i64);
        let bn = nn::batch_norm1d(&root / "bn", i, bn_config);
        let fc1 = nn::linear(&root / "fc1", i, h, Default::default());
        let fc2 = nn::linear(&root / "fc2", h, h, Default::default());
        let fc3 = nn::linear(&root / "fc3", h, a, Default::default());
        let log_std = root.zeros("log_std", &[a]);
        Head { vs, bn, fc1, fc2, fc3, log_std, dims }
    }

    /// Read a head file written by [`Head::save`]; names and shapes must match `dims`.
    pub fn load(path: &Path, dims: HeadDims, device: Device) -> Result<Head, PolicyError> {
        let head = Head::new(dims, device);
        tensors::load_into(&head.vs, &weights::read_f32_safetensors(path)?, path)?;
        Ok(head)
    }

    pub fn save(&self, path: &Path) -> Result<(), PolicyError> {
        let meta = [("mcr.kind".to_owned(), "bc-head".to_owned())];
        Ok(weights::write_safetensors(
            path,
            &tensors::save_from(&self.vs)?,
            meta.into_iter().collect(),
        )?)
    }

    pub fn dims(&self) -> HeadDims {
        self.dims
    }

    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// Normalised action means for `input` `[N, input_dim]`. In training mode BatchNorm uses the
    /// batch's statistics and updates its running ones (momentum 0.1, as PyTorch).
    pub fn forward_t(&self, input: &Tensor, train: bool) -> Result<Tensor, PolicyError> {
        let size = input.size();
        if size.len() != 2 || size[1] != self.dims.input_dim() as i64 {
            return Err(PolicyError::Input(format!(
                "head input has shape {size:?}, expected [N, {}]",
                self.dims.input_dim()
            )));
        }
        if train && size[0] < 2 {
            return Err(PolicyError::Input(
                "training BatchNorm needs at least 2 samples per batch".into(),
            ));
        }
        let x = input
            .f_to_kind(Kind::Float)
            .and_then(|x| x.f_to_device(self.vs.device()))
            .map_err(PolicyError::torch)?;
        Ok(x.apply_t(&self.bn, train)
            .apply(&self.fc1)
            .relu()
            .apply(&self.fc2)
            .relu()
            .apply(&self.fc3))
    }

    /// Mean negative log-likelihood of normalised `actions` `[N, action_dim]` under the head's
    /// Gaussian.
    pub fn nll(
        &self,
        input: &Tensor,
        actions: &Tensor,
        train: bool,
    ) -> Result<Tensor, PolicyError> {
        let mean = self.forward_t(input, train)?;
        if actions.size() != mean.size() {
            return Err(PolicyError::Input(format!(
                "actions have shape {:?}, expected {:?}",
                actions.size(),
                mean.size()
            )));
        }
        let actions = actions.f_to_device(mean.device()).map_err(PolicyError::torch)?;
        let z = (actions - &mean) * self.log_std.exp().reciprocal();
        let log_two_pi = (2.0 * std::f64::consts::PI).ln();
        let per_sample = z.square().sum_dim_intlist(-1, false, Kind::Float) * 0.5
            + self.log_std.sum(Kind::Float)
            + 0.5 * log_two_pi * self.dims.action_dim as f64;
        Ok(per_sample.mean(Kind::Float))
    }
}

impl std::fmt::Debug for Head {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Head").field("dims", &self.dims).finish()
    }
}
