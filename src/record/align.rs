//! How a replayed flange path lines up with a recorded one in time: `mcr replay`'s verdict on
//! whether a demo replays as it was recorded.

/// How the replayed flange path lines up with the recorded one.
#[derive(Debug, PartialEq)]
pub struct PathAlignment {
    /// The largest distance between the paths, metres.
    pub error_m: f64,
    /// Steps compared (inside the recording).
    pub compared: usize,
    /// When the first action took effect, seconds after the recording's first stamp.
    pub first_action_s: f64,
}

/// Compare the replayed flange (before each step) with the recorded joint states on their own
/// clock. The recorder cannot know when, on the cell's clock, the first action took effect: a
/// loaded machine or the network delays it, and a lock-step stand-in can run behind the loop.
/// So every recorded stamp in the recording's first 10 s is tried as that moment; the best one
/// counts, and it must hold for the whole path at once (with at least 3/4 of the steps inside
/// the recording). Positions between stamps are interpolated.
pub fn align_path(
    replayed: &[nalgebra::Vector3<f64>],
    recorded: &[(i64, nalgebra::Vector3<f64>)],
    period_ns: i64,
) -> Option<PathAlignment> {
    let first = recorded.first()?.0;
    let at = |t: i64| -> Option<nalgebra::Vector3<f64>> {
        let i = recorded.partition_point(|(s, _)| *s < t);
        let (t1, p1) = recorded.get(i)?;
        if *t1 == t {
            return Some(*p1);
        }
        let (t0, p0) = recorded.get(i.checked_sub(1)?)?;
        // Interpolating across a gap of more than a control period would invent the motion.
        (t1 - t0 <= period_ns).then(|| p0 + (p1 - p0) * ((t - t0) as f64 / (t1 - t0) as f64))
    };
    let need = (replayed.len() * 3).div_ceil(4).max(1);
    recorded
        .iter()
        .take_while(|(s, _)| *s - first <= 10_000_000_000)
        .filter_map(|&(a0, _)| {
            let errors: Vec<f64> = replayed
                .iter()
                .enumerate()
                .filter_map(|(k, p)| at(a0 + k as i64 * period_ns).map(|r| (r - p).norm()))
                .collect();
            (errors.len() >= need).then(|| PathAlignment {
                error_m: errors.iter().fold(0.0, |a, &e| a.max(e)),
                compared: errors.len(),
                first_action_s: (a0 - first) as f64 * 1e-9,
            })
        })
        .min_by(|a, b| a.error_m.total_cmp(&b.error_m))
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::align_path;

    /// A flange moving 1 cm per 100 ms step along x, sampled by a 100 Hz joint stream.
    fn recorded(lag_steps: i64, len_steps: i64) -> Vec<(i64, Vector3<f64>)> {
        (0..len_steps * 10)
            .map(|i| {
                (
                    1_000 + i * 10_000_000,
                    Vector3::new(((i - lag_steps * 10).max(0) as f64) * 0.001, 0.0, 0.0),
                )
            })
            .collect()
    }

    #[test]
    fn a_late_start_is_found_and_a_different_path_is_not_hidden() {
        let replayed: Vec<Vector3<f64>> =
            (0..30).map(|k| Vector3::new(k as f64 * 0.01, 0.0, 0.0)).collect();
        let a = align_path(&replayed, &recorded(7, 40), 100_000_000).expect("aligns");
        assert!(
            a.error_m < 1e-9 && (a.first_action_s - 0.7).abs() < 1e-6 && a.compared == 30,
            "{a:?}"
        );
        // Twice the speed cannot be lined up by any start.
        let fast: Vec<Vector3<f64>> =
            (0..30).map(|k| Vector3::new(k as f64 * 0.02, 0.0, 0.0)).collect();
        assert!(align_path(&fast, &recorded(7, 40), 100_000_000).expect("aligns").error_m > 0.05);
        // A recording far shorter than the replay is not a match by omission.
        assert!(align_path(&replayed, &recorded(0, 10), 100_000_000).is_none());
    }
}
