//! The operator's side of a session on the arm, shared by keyboard demos (`mcr teleop`) and
//! operator-run trials (`mcr eval --robot`): the keys' state machine ([`Teleop`]), the slow
//! return home before each episode on a real cell, and the emergency stop's latch and release,
//! which must behave the same in both. Time and the joints come in as arguments; the terminal,
//! DDS and the files stay in the commands.

use std::time::Instant;

use super::{EpisodeEvent, Key, Mode, Teleop};
use crate::robot::homing::{HomeMotion, Homing, HomingError, Progress};

/// What a key press means for the session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Press {
    /// Latched: every command is zero until space.
    EmergencyStop,
    /// Space released the stop while the arm was on its way home: the way home goes on, and no
    /// episode starts yet.
    ResumedHoming,
    /// Space: an episode starts, or the one the stop interrupted goes on (`resumed`: the stop
    /// was released).
    Started {
        resumed: bool,
    },
    /// Space, but not now: why.
    NotYet(&'static str),
    Finished {
        success: bool,
    },
    Discarded,
    Quit,
}

pub struct OperatorSession {
    pub keys: Teleop,
    /// The arm on its way home before the next episode.
    homing: Option<Homing>,
    /// Whether it got home since the last episode started.
    homed: bool,
}

impl OperatorSession {
    pub fn new(keys: Teleop) -> OperatorSession {
        OperatorSession { keys, homing: None, homed: false }
    }

    /// Whether the arm is on its way home (the actor drives it there, the operator waits).
    pub fn homing(&self) -> bool {
        self.homing.is_some()
    }

    /// Between episodes on a real cell (the caller knows it is one and that none is open): send
    /// the arm home at `motion`'s speed, the gripper open, unless it got there since the last
    /// episode, is on its way, or the stop is latched. When the way home starts now: what the
    /// operator is told.
    pub fn home_before_next(&mut self, motion: &HomeMotion, now: Instant) -> Option<String> {
        if self.homed || self.homing.is_some() || self.keys.mode != Mode::Idle {
            return None;
        }
        self.homing = Some(Homing::start(motion, now));
        self.keys.gripper = 0.0;
        Some(format!(
            "returning to home (calib/home.toml) at {} rad/s, the gripper open; e stops it",
            motion.speed_rad_s
        ))
    }

    /// `key` pressed at `now`; None for keys that change nothing of the session (motion, speed,
    /// gripper, or a verdict with no episode running).
    pub fn press(&mut self, key: Key, now: Instant) -> Option<Press> {
        if key == Key::Start && self.homing.is_some() && self.keys.mode == Mode::Idle {
            return Some(Press::NotYet("the arm is returning home"));
        }
        let was_stopped = self.keys.mode == Mode::Stopped;
        Some(match self.keys.press(key, now)? {
            EpisodeEvent::EmergencyStop => Press::EmergencyStop,
            EpisodeEvent::Started if self.homing.is_some() => {
                self.keys.mode = Mode::Idle;
                Press::ResumedHoming
            }
            EpisodeEvent::Started => {
                self.homed = false;
                Press::Started { resumed: was_stopped }
            }
            EpisodeEvent::Finished { success } => Press::Finished { success },
            EpisodeEvent::Discarded => Press::Discarded,
            EpisodeEvent::Quit => Press::Quit,
        })
    }

    /// After each step at `now`, with the arm's joints then and whether the step moved: the way
    /// home's progress (None when the arm is not on its way). On arrival the next episode may
    /// start; a way home that stalls is an error that says what to do.
    pub fn watch_homing(
        &mut self,
        now: Instant,
        joints: Option<&[f64; 6]>,
        moved: bool,
    ) -> Result<Option<Progress>, HomingError> {
        let Some(h) = &mut self.homing else { return Ok(None) };
        let progress = h.watch(now, joints, moved)?;
        if let Progress::Arrived { .. } = progress {
            self.homing = None;
            self.homed = true;
        }
        Ok(Some(progress))
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    const HOME: [f64; 6] = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];

    fn session() -> OperatorSession {
        OperatorSession::new(Teleop::new(0.1, 0.5, Duration::from_millis(150)))
    }

    fn motion() -> HomeMotion {
        HomeMotion { target_rad: HOME, speed_rad_s: 0.2, tolerance_rad: 0.005 }
    }

    #[test]
    fn on_a_real_cell_an_episode_waits_for_home_and_the_stop_holds_through_both() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut s = session();
        let away = [0.3, -1.2, 1.2, -1.57, -1.57, 0.0];
        assert!(s
            .home_before_next(&motion(), at(0))
            .is_some_and(|said| said.contains("0.2 rad/s")));
        assert!(s.homing());
        assert!(
            s.home_before_next(&motion(), at(10)).is_none(),
            "a second way home while one runs"
        );
        // Space waits for home.
        assert_eq!(s.press(Key::Start, at(100)), Some(Press::NotYet("the arm is returning home")));
        assert_eq!(s.keys.mode, Mode::Idle);
        // The stop on the way home, released: the way home goes on, no episode.
        assert_eq!(s.press(Key::EmergencyStop, at(200)), Some(Press::EmergencyStop));
        assert_eq!(s.keys.mode, Mode::Stopped);
        assert_eq!(s.press(Key::Start, at(300)), Some(Press::ResumedHoming));
        assert!(s.homing() && s.keys.mode == Mode::Idle);
        assert!(matches!(
            s.watch_homing(at(400), Some(&away), true),
            Ok(Some(Progress::OnTheWay { .. }))
        ));
        assert!(matches!(
            s.watch_homing(at(500), Some(&HOME), true),
            Ok(Some(Progress::Arrived { .. }))
        ));
        assert!(!s.homing() && s.watch_homing(at(600), Some(&HOME), true) == Ok(None));
        assert!(s.home_before_next(&motion(), at(700)).is_none(), "home again before any episode");
        // Now space starts the episode; a stop inside it, released, resumes it.
        assert_eq!(s.press(Key::Start, at(800)), Some(Press::Started { resumed: false }));
        assert_eq!(s.keys.mode, Mode::Recording);
        assert!(s.home_before_next(&motion(), at(900)).is_none(), "homing while an episode runs");
        assert_eq!(s.press(Key::EmergencyStop, at(1000)), Some(Press::EmergencyStop));
        assert!(
            s.home_before_next(&motion(), at(1100)).is_none(),
            "homing while the stop is latched"
        );
        assert_eq!(s.press(Key::Start, at(1200)), Some(Press::Started { resumed: true }));
        assert_eq!(s.press(Key::StopSuccess, at(1300)), Some(Press::Finished { success: true }));
        // After the episode, home first again.
        assert!(s.home_before_next(&motion(), at(1400)).is_some());
        assert_eq!(s.press(Key::Quit, at(1500)), Some(Press::Quit));
    }

    #[test]
    fn keys_that_change_nothing_say_nothing_and_a_stalled_way_home_is_an_error() {
        let t0 = Instant::now();
        let mut s = session();
        assert_eq!(s.press(Key::Move { axis: 2, sign: 1 }, t0), None);
        assert_eq!(s.press(Key::StopFailure, t0), None, "a verdict with no episode");
        assert_eq!(s.press(Key::Discard, t0), None);
        assert!(s.home_before_next(&motion(), t0).is_some());
        let stuck = [0.3, -1.2, 1.2, -1.57, -1.57, 0.0];
        let mut result = Ok(None);
        for k in 0..200 {
            result = s.watch_homing(t0 + Duration::from_millis(100 * k), Some(&stuck), true);
            if result.is_err() {
                break;
            }
        }
        assert!(matches!(result, Err(HomingError::Stalled { .. })), "{result:?}");
    }
}
