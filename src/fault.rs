//! Fault injection for the fail-safe tests: `MCR_FAULT` makes a running node fail in one
//! chosen way, so a test can watch what the arm does when the actor panics or stalls, or the ROS
//! thread dies. Read once at start; a node with a fault armed says so loudly in its log.
//!
//! `MCR_FAULT=actor-panic:STEP`, `actor-stall:STEP:MS`, `actor-delay:MS` (every step: a slow
//! encoder) or `ros-thread-panic:MS` (after start);
//! for `mcr serve`, the encoder host, `features-delay:MS[:JITTER_MS]` (each features message held
//! back this long, give or take up to the jitter, evenly drawn) or `features-loss:PERCENT` (that
//! share of them never sent), which stand in for a slow or lossy link where the kernel has no
//! netem.

use std::time::Duration;

/// One way to fail.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// The actor panics at this control step.
    ActorPanic { step: u64 },
    /// The actor blocks this long at this control step.
    ActorStall { step: u64, stall: Duration },
    /// The actor takes this much longer at every step (an encoder slower than the robot PC's).
    ActorDelay { delay: Duration },
    /// The ROS thread panics this long after it started.
    RosThreadPanic { after: Duration },
    /// `mcr serve` holds every features message back this long, ± up to `jitter` (seeded), before
    /// it sends it.
    FeaturesDelay { delay: Duration, jitter: Duration },
    /// `mcr serve` drops this percentage of its features messages (seeded, so runs repeat).
    FeaturesLoss { percent: u8 },
}

pub const ENV: &str = "MCR_FAULT";

/// An `MCR_FAULT` value that names no fault.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("MCR_FAULT={0:?}: expected actor-panic:STEP, actor-stall:STEP:MS, actor-delay:MS, ros-thread-panic:MS, features-delay:MS[:JITTER_MS] (jitter at most the delay) or features-loss:PERCENT")]
pub struct FaultSpecError(pub String);

impl Fault {
    /// The fault `MCR_FAULT` arms, if any; a value that does not parse is an error, never ignored.
    pub fn from_env() -> Result<Option<Fault>, FaultSpecError> {
        match std::env::var(ENV) {
            Ok(v) if !v.is_empty() => Fault::parse(&v).map(Some),
            _ => Ok(None),
        }
    }

    pub fn parse(text: &str) -> Result<Fault, FaultSpecError> {
        let bad = || FaultSpecError(text.to_owned());
        let parts: Vec<&str> = text.split(':').collect();
        let num = |s: &str| s.parse::<u64>().map_err(|_| bad());
        match parts.as_slice() {
            ["actor-panic", step] => Ok(Fault::ActorPanic { step: num(step)? }),
            ["actor-stall", step, ms] => {
                Ok(Fault::ActorStall { step: num(step)?, stall: Duration::from_millis(num(ms)?) })
            }
            ["actor-delay", ms] => Ok(Fault::ActorDelay { delay: Duration::from_millis(num(ms)?) }),
            ["ros-thread-panic", ms] => {
                Ok(Fault::RosThreadPanic { after: Duration::from_millis(num(ms)?) })
            }
            ["features-delay", ms] => Ok(Fault::FeaturesDelay {
                delay: Duration::from_millis(num(ms)?),
                jitter: Duration::ZERO,
            }),
            ["features-delay", ms, jitter] => match (num(ms)?, num(jitter)?) {
                (ms, jitter) if jitter <= ms => Ok(Fault::FeaturesDelay {
                    delay: Duration::from_millis(ms),
                    jitter: Duration::from_millis(jitter),
                }),
                _ => Err(bad()),
            },
            ["features-loss", p] => match num(p)? {
                p @ 0..=100 => Ok(Fault::FeaturesLoss { percent: p as u8 }),
                _ => Err(bad()),
            },
            _ => Err(bad()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_specs_parse_or_are_refused() {
        assert_eq!(Fault::parse("actor-panic:20"), Ok(Fault::ActorPanic { step: 20 }));
        assert_eq!(
            Fault::parse("actor-stall:5:2000"),
            Ok(Fault::ActorStall { step: 5, stall: Duration::from_secs(2) })
        );
        assert_eq!(
            Fault::parse("actor-delay:150"),
            Ok(Fault::ActorDelay { delay: Duration::from_millis(150) })
        );
        assert_eq!(
            Fault::parse("ros-thread-panic:1500"),
            Ok(Fault::RosThreadPanic { after: Duration::from_millis(1500) })
        );
        assert_eq!(
            Fault::parse("features-delay:300"),
            Ok(Fault::FeaturesDelay { delay: Duration::from_millis(300), jitter: Duration::ZERO })
        );
        assert_eq!(
            Fault::parse("features-delay:2:1"),
            Ok(Fault::FeaturesDelay {
                delay: Duration::from_millis(2),
                jitter: Duration::from_millis(1)
            })
        );
        assert_eq!(Fault::parse("features-loss:20"), Ok(Fault::FeaturesLoss { percent: 20 }));
        for bad in [
            "actor-panic",
            "actor-panic:x",
            "explode:1",
            "actor-stall:1",
            "actor-delay",
            "features-loss:101",
            "features-delay:2:3",
        ] {
            let e = Fault::parse(bad).expect_err(bad);
            assert!(
                e == FaultSpecError(bad.to_owned())
                    && e.to_string().contains("expected actor-panic")
            );
        }
    }
}
