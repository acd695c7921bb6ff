//! MCR's three pre-training objectives, as the authors' released trainer computes them, on a
//! batch of encoder features `z: [B, 5, D]` (frames in [`sampler`](super::sampler) order):
//!
//! - **time contrast** (R3M's form): anchor s2, positive s1, negatives s0 and three in-batch
//!   shuffles of s2; anchor s0, positive s1, negatives s2 and three shuffles of s0; averaged;
//! - **dynamics alignment**: InfoNCE between z at s0 (and s2) and an MLP projection of its own
//!   state-action window, the other timestep's window the single negative; averaged;
//! - **action prediction**: an MLP from z to the 7-d action, MSE over all five frames.
//!
//! Similarity is S(a, b) = −‖a − b‖₂ (not squared, no temperature, features not normalised),
//! and each contrastive term is −log(ε + e^pos / (ε + Σ e^·)) with ε = 1e-8, the sum over the
//! positive and the negatives. `tests/python/pretrain_reference.py` is the PyTorch reference.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::sampler::{S0, S1, S2};
use crate::spaces::{ACTION_DIM, PROPRIO_DIM};

const EPSILON: f64 = 1e-8;
/// The sizes of a data set's states and actions, which size the heads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DataDims {
    pub state: usize,
    pub action: usize,
}

impl DataDims {
    /// mcr's own episodes: the cell's 16-d proprioception and 7-d actions.
    pub const CELL: DataDims = DataDims { state: PROPRIO_DIM, action: ACTION_DIM };

    /// The state-action window: three states with the two actions between them interleaved.
    pub fn window(self) -> usize {
        3 * self.state + 2 * self.action
    }
}
const DYNAMICS_HIDDEN: i64 = 1024;
const ACTION_BOTTLENECK: i64 = 50;
const ACTION_HIDDEN: i64 = 512;

/// Which terms enter the loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ObjectiveSet {
    pub tcl: bool,
    pub dynamics: bool,
    pub action: bool,
}

impl ObjectiveSet {
    pub const MCR: ObjectiveSet = ObjectiveSet { tcl: true, dynamics: true, action: true };
}

impl std::fmt::Display for ObjectiveSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names: Vec<&str> = [(self.dynamics, "dyn"), (self.action, "act"), (self.tcl, "tcl")]
            .iter()
            .filter(|(on, _)| *on)
            .map(|(_, n)| *n)
            .collect();
        f.write_str(&names.join(","))
    }
}

impl std::str::FromStr for ObjectiveSet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut set = ObjectiveSet { tcl: false, dynamics: false, action: false };
        for name in s.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            match name {
                "tcl" => set.tcl = true,
                "dyn" => set.dynamics = true,
                "act" => set.action = true,
                _ => {
                    return Err(format!(
                    "unknown objective {name:?}; expected a comma-separated list of dyn, act, tcl"
                ))
                }
            }
        }
        if set == (ObjectiveSet { tcl: false, dynamics: false, action: false }) {
            return Err(
                "no objective given; expected a comma-separated list of dyn, act, tcl".into()
            );
        }
        Ok(set)
    }
}

/// One batch's loss terms (scalars). Terms not in the set are still computed, for the curves,
/// but only the set's enter [`Losses::total`].
pub struct Losses {
    pub tcl: Tensor,
    pub dynamics: Tensor,
    pub action: Tensor,
}

impl Losses {
    pub fn total(&self, set: ObjectiveSet) -> Tensor {
        let zero = self.tcl.zeros_like();
        [(set.tcl, &self.tcl), (set.dynamics, &self.dynamics), (set.action, &self.action)]
            .into_iter()
            .filter(|(on, _)| *on)
            .fold(zero, |acc, (_, t)| acc + t)
    }
}

/// The two small heads the objectives train beside the encoder.
pub struct Heads {
    dynamics: nn::Sequential,
    action: nn::Sequential,
}

impl Heads {
    /// Heads for `feature_dim`-d features and the data's `dims`, named as
    /// `tests/python/pretrain_reference.py` names the same `nn.Sequential`s (`dynamics.0.weight`,
    /// …, `action.7.bias`).
    pub fn new(root: &nn::Path, feature_dim: i64, dims: DataDims) -> Heads {
        let d = root / "dynamics";
        let dynamics = nn::seq()
            .add(nn::linear(&d / "0", dims.window() as i64, DYNAMICS_HIDDEN, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&d / "2", DYNAMICS_HIDDEN, feature_dim, Default::default()));
        let a = root / "action";
        let action = nn::seq()
            .add(nn::linear(&a / "0", feature_dim, ACTION_BOTTLENECK, Default::default()))
            .add(nn::layer_norm(&a / "1", vec![ACTION_BOTTLENECK], Default::default()))
            .add_fn(|x| x.tanh())
            .add(nn::linear(&a / "3", ACTION_BOTTLENECK, ACTION_HIDDEN, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&a / "5", ACTION_HIDDEN, ACTION_HIDDEN, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&a / "7", ACTION_HIDDEN, dims.action as i64, Default::default()));
        Heads { dynamics, action }
    }

    /// The loss terms for features `z: [B, 5, D]`, the windows around s0 and s2
    /// `windows: [B, 2, window]`, the five frames' actions `actions: [B, 5, action]`, and the
    /// in-batch shuffles of s0 and s2 (`[3, B]` each, indices into the batch).
    pub fn losses(
        &self,
        z: &Tensor,
        windows: &Tensor,
        actions: &Tensor,
        shuffles_s0: &Tensor,
        shuffles_s2: &Tensor,
    ) -> Losses {
        let (es0, es1, es2) =
            (z.select(1, S0 as i64), z.select(1, S1 as i64), z.select(1, S2 as i64));
        let negatives = |anchor: &Tensor, shuffles: &Tensor| -> Tensor {
            let n = shuffles.size()[0];
            let sims: Vec<Tensor> = (0..n)
                .map(|k| similarity(anchor, &anchor.index_select(0, &shuffles.get(k))))
                .collect();
            Tensor::stack(&sims, -1).exp().sum_dim_intlist(-1, false, Kind::Float)
        };
        let (sim_0_2, sim_1_2, sim_0_1) =
            (similarity(&es2, &es0), similarity(&es2, &es1), similarity(&es1, &es0));
        let later =
            contrast(&sim_1_2, &(sim_0_2.exp() + sim_1_2.exp() + negatives(&es2, shuffles_s2)));
        let earlier =
            contrast(&sim_0_1, &(sim_0_1.exp() + sim_0_2.exp() + negatives(&es0, shuffles_s0)));
        let tcl = ((later + earlier) / 2.0).mean(Kind::Float);

        let projected = self.dynamics.forward(windows); // [B, 2, D]
        let (p0, p2) = (projected.select(1, 0), projected.select(1, 1));
        let align = |anchor: &Tensor, own: &Tensor, other: &Tensor| {
            let (pos, neg) = (similarity(anchor, own), similarity(anchor, other));
            contrast(&pos, &(pos.exp() + neg.exp()))
        };
        let dynamics = ((align(&es0, &p0, &p2) + align(&es2, &p2, &p0)) / 2.0).mean(Kind::Float);

        let predicted = self.action.forward(z);
        let action = (predicted - actions).square().mean(Kind::Float);
        Losses { tcl, dynamics, action }
    }
}

/// S(a, b) = −‖a − b‖₂ over the last dimension.
fn similarity(a: &Tensor, b: &Tensor) -> Tensor {
    -(a - b).linalg_norm(2.0, [-1i64].as_slice(), false, Kind::Float)
}

/// −log(ε + e^pos / (ε + Σ)), where Σ already holds e^pos and the negatives' terms.
fn contrast(pos: &Tensor, sum: &Tensor) -> Tensor {
    -(pos.exp() / (sum + EPSILON) + EPSILON).log()
}
