//! `mcr encode`.

use anyhow::Context;
use tch::Tensor;

use mcr::policy::{Encoder, Preprocessor};

use crate::cli::EncodeArgs;

pub fn run(args: &EncodeArgs) -> anyhow::Result<()> {
    let compute = super::compute(&args.compute)?;
    let encoder = Encoder::load(&args.encoder, compute)?;
    tracing::info!(
        "encoder {} ({}, {:?}) on {:?}",
        encoder.source(),
        encoder.backbone(),
        encoder.precision(),
        compute.device
    );
    let mut pre = Preprocessor::default();
    let bar =
        super::progress_bar(args.images.len() as u64, "{bar:30} {pos}/{len} images {elapsed}");
    let dim = encoder.backbone().feature_dim();
    let mut features = Vec::with_capacity(args.images.len() * dim);
    for chunk in args.images.chunks(args.batch.max(1)) {
        let mut batch = Vec::with_capacity(chunk.len() * 3 * 224 * 224);
        for path in chunk {
            let img = image::open(path)
                .with_context(|| format!("reading image {}", path.display()))?
                .to_rgb8();
            let (w, h) = img.dimensions();
            batch.extend(
                pre.run_packed(w, h, img.as_raw())
                    .with_context(|| format!("preprocessing {}", path.display()))?,
            );
        }
        let x = Tensor::from_slice(&batch).view([chunk.len() as i64, 3, 224, 224]);
        let f = encoder.encode(&x)?.to_device(tch::Device::Cpu).view([-1]);
        features.extend(Vec::<f32>::try_from(&f).context("copying features off the device")?);
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    mcr::npy::write_f32(&args.out, &[args.images.len(), dim], &features)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {} × {dim} features to {}", args.images.len(), args.out.display());
    Ok(())
}
