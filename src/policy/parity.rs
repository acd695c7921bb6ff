//! The parity figures that decide whether an int8 encoder may run: how closely its features,
//! and the head's actions on them, follow the fp32 encoder's on recorded frames. Beside the
//! encoders it compares, so that neither the fp32 families nor the int8 path imports the other's
//! checks.

use tch::{Device, Kind, Tensor};

use super::{tensors, Encoder, Policy, PolicyError};

/// The mean cosine similarity between int8 and fp32 features, on held-out recorded frames, that
/// an int8 encoder needs before it may run.
pub const INT8_MIN_MEAN_COSINE: f64 = 0.995;
/// The share of the fp32 head's action variance, on the same frames, that the head on int8
/// features must reproduce (R²).
pub const INT8_MIN_ACTION_R2: f64 = 0.98;
/// How closely an int8 encoder follows its fp32 original on a set of frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Parity {
    pub frames: usize,
    pub mean_cosine: f64,
    pub min_cosine: f64,
    /// 1 − Σ(a₈ − a₃₂)² / Σ(a₃₂ − ā₃₂)² over every normalised action dimension of the head's
    /// output; None when there is no head (benchmarks).
    pub action_r2: Option<f64>,
}

impl Parity {
    pub fn passes(&self) -> bool {
        self.mean_cosine >= INT8_MIN_MEAN_COSINE
            && self.action_r2.is_none_or(|r2| r2 >= INT8_MIN_ACTION_R2)
    }
}

impl std::fmt::Display for Parity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "on {} frames, feature cosine mean {:.5} (at least {INT8_MIN_MEAN_COSINE} needed), min {:.5}",
            self.frames, self.mean_cosine, self.min_cosine
        )?;
        match self.action_r2 {
            Some(r2) => {
                write!(f, "; the head's actions R² {r2:.4} (at least {INT8_MIN_ACTION_R2} needed)")
            }
            None => Ok(()),
        }
    }
}

/// Parity of `int8` with `reference` on `images`, features only.
pub fn feature_parity(
    reference: &Encoder,
    int8: &Encoder,
    images: &Tensor,
) -> Result<Parity, PolicyError> {
    let (mean_cosine, min_cosine) =
        tensors::cosines(&reference.encode(images)?, &int8.encode(images)?)?;
    Ok(Parity { frames: images.size()[0] as usize, mean_cosine, min_cosine, action_r2: None })
}

impl Policy {
    /// Parity of `int8` with this policy's own encoder on `images` with their proprioception
    /// `proprio` (`[N, 16]`, real units): features, and the head's actions on each.
    pub fn int8_parity(
        &self,
        int8: &Encoder,
        images: &Tensor,
        proprio: &Tensor,
    ) -> Result<Parity, PolicyError> {
        let proprio = self.manifest.normalization.proprio_rows(proprio);
        let device = self.head.var_store().device();
        let actions = |features: Tensor| -> Result<Tensor, PolicyError> {
            let input = Tensor::cat(&[features.to_device(device), proprio.to_device(device)], 1);
            Ok(tch::no_grad(|| self.head.forward_t(&input, false))?
                .to_device(Device::Cpu)
                .to_kind(Kind::Double))
        };
        let (reference, quantised) =
            (self.encoder()?.encode(images)?.to_device(Device::Cpu), int8.encode(images)?);
        let (mean_cosine, min_cosine) = tensors::cosines(&reference, &quantised)?;
        let (a32, a8) = (actions(reference)?, actions(quantised)?);
        let residual = (&a8 - &a32).square().sum(Kind::Double).double_value(&[]);
        let spread = (&a32 - a32.mean_dim(0, true, Kind::Double))
            .square()
            .sum(Kind::Double)
            .double_value(&[]);
        let action_r2 = if spread > 0.0 { 1.0 - residual / spread } else { f64::NEG_INFINITY };
        Ok(Parity {
            frames: images.size()[0] as usize,
            mean_cosine,
            min_cosine,
            action_r2: Some(action_r2),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parity_needs_both_figures() {
        let p = |mean_cosine, action_r2| Parity {
            frames: 8,
            mean_cosine,
            min_cosine: mean_cosine,
            action_r2,
        };
        assert!(p(0.999, Some(0.99)).passes());
        assert!(!p(0.99, Some(0.99)).passes(), "cosine below the bound");
        assert!(!p(0.999, Some(0.9)).passes(), "actions below the bound");
        assert!(p(0.999, None).passes(), "features only (benchmarks)");
        let shown = p(0.9, Some(0.5)).to_string();
        assert!(
            shown.contains("0.90000")
                && shown.contains("0.5000")
                && shown.contains("0.995")
                && shown.contains("0.98"),
            "{shown}"
        );
    }
}
