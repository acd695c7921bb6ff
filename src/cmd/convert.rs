//! `mcr convert`.

use anyhow::Context;

use crate::cli::ConvertArgs;

pub fn run(args: &ConvertArgs) -> anyhow::Result<()> {
    if let Some(dir) = args.output.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let options = mcr::weights::ConvertOptions { family: args.family, heads: args.heads };
    let report = mcr::weights::convert_checkpoint(&args.input, &args.output, options)?;
    println!(
        "converted {} ({:?}, sha256 {}) → {}: {} {} with {} tensors, preprocessed as {}",
        args.input.display(),
        report.source_format,
        report.source_sha256,
        args.output.display(),
        report.family,
        report.backbone,
        report.tensors_written,
        report.family.recipe()
    );
    if !report.dropped.is_empty() {
        println!(
            "left out {} entries the frozen encoder does not use (num_batches_tracked, classifiers, MAE decoders)",
            report.dropped.len()
        );
    }
    if report.outside_encoder > 0 {
        println!(
            "ignored {} entries outside the R3M convnet (language and reward modules)",
            report.outside_encoder
        );
    }
    Ok(())
}
