//! `mcr encode`.

use anyhow::Context;

use mcr::policy::Encoder;

use crate::cli::EncodeArgs;

pub fn run(args: &EncodeArgs) -> anyhow::Result<()> {
    let compute = super::compute(&args.compute)?;
    let encoder = Encoder::load(&args.encoder, compute)?;
    let mut pre = encoder.preprocessor();
    tracing::info!(
        "encoder {} ({} {}, {:?}) on {:?}, frames preprocessed as {}",
        encoder.source(),
        encoder.family(),
        encoder.backbone(),
        encoder.precision(),
        compute.device,
        pre.version()
    );
    let bar =
        super::progress_bar(args.images.len() as u64, "{bar:30} {pos}/{len} images {elapsed}");
    let dim = encoder.backbone().feature_dim();
    let mut features = Vec::with_capacity(args.images.len() * dim);
    let mut inputs = Vec::new();
    for chunk in args.images.chunks(args.batch.max(1)) {
        let mut batch = Vec::new();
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
        let f = encoder.encode_pixels(&batch)?.to_device(tch::Device::Cpu).view([-1]);
        features.extend(Vec::<f32>::try_from(&f).context("copying features off the device")?);
        if args.inputs_out.is_some() {
            inputs.extend(batch);
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    if let Some(path) = &args.inputs_out {
        let side = pre.side() as usize;
        mcr::npy::write_f32(path, &[args.images.len(), 3, side, side], &inputs)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    mcr::npy::write_f32(&args.out, &[args.images.len(), dim], &features)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {} × {dim} features to {}", args.images.len(), args.out.display());
    Ok(())
}
