//! `mcr convert`.

use anyhow::Context;

use crate::cli::ConvertArgs;

pub fn run(args: &ConvertArgs) -> anyhow::Result<()> {
    if let Some(dir) = args.output.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let report = mcr::weights::convert_checkpoint(&args.input, &args.output)?;
    println!(
        "converted {} ({:?}, sha256 {}) → {}: {} with {} tensors",
        args.input.display(),
        report.source_format,
        report.source_sha256,
        args.output.display(),
        report.backbone,
        report.tensors_written
    );
    if !report.dropped.is_empty() {
        println!(
            "left out {} entries the frozen encoder does not use (num_batches_tracked, fc.*)",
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
