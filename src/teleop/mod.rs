//! Keyboard teleoperation, as logic only: the key map, which motion keys are held (terminals
//! send repeats, not releases, so a key counts as held until `hold` after its last repeat), the
//! speed setting, the gripper, the episode state machine, and the operator's session around it
//! (`session`: the return home and the stop, shared with operator-run trials). The terminal and
//! DDS live in `mcr teleop` and `mcr eval --robot`; everything here takes time as an argument.

use std::time::{Duration, Instant};

use nalgebra::Vector3;

use crate::spaces::Action;

mod session;
pub use session::{OperatorSession, Press};

/// What a key does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Key {
    /// Translate along base axis 0..3 or rotate about axis 3..6, in direction ±1.
    Move {
        axis: usize,
        sign: i8,
    },
    GripperClose,
    GripperOpen,
    Faster,
    Slower,
    Start,
    StopSuccess,
    StopFailure,
    Discard,
    Quit,
    EmergencyStop,
}

/// The key map, also what the terminal UI prints.
pub const KEYS: &[(char, &str, Key)] = &[
    ('w', "+x", Key::Move { axis: 0, sign: 1 }),
    ('s', "-x", Key::Move { axis: 0, sign: -1 }),
    ('a', "+y", Key::Move { axis: 1, sign: 1 }),
    ('d', "-y", Key::Move { axis: 1, sign: -1 }),
    ('r', "+z", Key::Move { axis: 2, sign: 1 }),
    ('f', "-z", Key::Move { axis: 2, sign: -1 }),
    ('u', "+roll", Key::Move { axis: 3, sign: 1 }),
    ('o', "-roll", Key::Move { axis: 3, sign: -1 }),
    ('i', "+pitch", Key::Move { axis: 4, sign: 1 }),
    ('k', "-pitch", Key::Move { axis: 4, sign: -1 }),
    ('j', "+yaw", Key::Move { axis: 5, sign: 1 }),
    ('l', "-yaw", Key::Move { axis: 5, sign: -1 }),
    ('c', "close gripper", Key::GripperClose),
    ('v', "open gripper", Key::GripperOpen),
    ('=', "faster", Key::Faster),
    ('-', "slower", Key::Slower),
    (' ', "start episode", Key::Start),
    ('y', "stop: success", Key::StopSuccess),
    ('n', "stop: failure", Key::StopFailure),
    ('x', "discard and re-record", Key::Discard),
    ('q', "quit", Key::Quit),
    ('e', "EMERGENCY STOP (space resumes)", Key::EmergencyStop),
];

pub fn key_for(c: char) -> Option<Key> {
    KEYS.iter().find(|(k, _, _)| *k == c.to_ascii_lowercase()).map(|(_, _, key)| *key)
}

/// What happened to the episode on a key press.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodeEvent {
    Started,
    Finished { success: bool },
    Discarded,
    Quit,
    EmergencyStop,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Idle,
    Recording,
    /// Zero commands until the operator presses start.
    Stopped,
}

pub struct Teleop {
    /// When each motion key was last seen.
    held: [Option<(i8, Instant)>; 6],
    pub hold: Duration,
    /// Top linear speed at speed level 1.0, m/s; rotation uses `angular_rad_s`.
    pub linear_m_s: f64,
    pub angular_rad_s: f64,
    pub speed: f64,
    pub gripper: f64,
    pub mode: Mode,
}

impl Teleop {
    pub fn new(linear_m_s: f64, angular_rad_s: f64, hold: Duration) -> Teleop {
        Teleop {
            held: [None; 6],
            hold,
            linear_m_s,
            angular_rad_s,
            speed: 1.0,
            gripper: 0.0,
            mode: Mode::Idle,
        }
    }

    /// Apply a key pressed at `now`.
    pub fn press(&mut self, key: Key, now: Instant) -> Option<EpisodeEvent> {
        match key {
            Key::Move { axis, sign } => {
                self.held[axis] = Some((sign, now));
                None
            }
            Key::GripperClose => {
                self.gripper = 1.0;
                None
            }
            Key::GripperOpen => {
                self.gripper = 0.0;
                None
            }
            Key::Faster => {
                self.speed = (self.speed * 1.5).min(2.0);
                None
            }
            Key::Slower => {
                self.speed = (self.speed / 1.5).max(0.1);
                None
            }
            Key::Start => match self.mode {
                Mode::Recording => None,
                Mode::Idle | Mode::Stopped => {
                    self.mode = Mode::Recording;
                    self.held = [None; 6];
                    Some(EpisodeEvent::Started)
                }
            },
            Key::StopSuccess | Key::StopFailure if self.mode == Mode::Recording => {
                self.mode = Mode::Idle;
                Some(EpisodeEvent::Finished { success: key == Key::StopSuccess })
            }
            Key::Discard if self.mode == Mode::Recording => {
                self.mode = Mode::Idle;
                Some(EpisodeEvent::Discarded)
            }
            Key::StopSuccess | Key::StopFailure | Key::Discard => None,
            Key::Quit => Some(EpisodeEvent::Quit),
            Key::EmergencyStop => {
                self.mode = Mode::Stopped;
                self.held = [None; 6];
                Some(EpisodeEvent::EmergencyStop)
            }
        }
    }

    /// The action for a control period of `period_s` ending now: held keys at the set speed.
    /// Nothing moves while stopped.
    pub fn action(&mut self, now: Instant, period_s: f64) -> Action {
        let mut v = [0.0; 6];
        for (axis, slot) in self.held.iter_mut().enumerate() {
            if let Some((sign, at)) = *slot {
                if now.saturating_duration_since(at) <= self.hold {
                    v[axis] = f64::from(sign);
                } else {
                    *slot = None;
                }
            }
        }
        if self.mode == Mode::Stopped {
            return Action::hold(self.gripper);
        }
        let lin = self.linear_m_s * self.speed * period_s;
        let ang = self.angular_rad_s * self.speed * period_s;
        Action {
            delta_position_m: Vector3::new(v[0], v[1], v[2]) * lin,
            delta_rotation_rad: Vector3::new(v[3], v[4], v[5]) * ang,
            gripper: self.gripper,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn held_keys_move_until_their_repeats_stop() {
        let t0 = Instant::now();
        let mut t = Teleop::new(0.1, 0.5, Duration::from_millis(200));
        t.press(key_for('r').expect("mapped"), t0);
        let a = t.action(t0 + Duration::from_millis(100), 0.1);
        assert!((a.delta_position_m.z - 0.01).abs() < 1e-12 && a.delta_position_m.x == 0.0);
        assert!(
            t.action(t0 + Duration::from_millis(300), 0.1).delta_position_m.norm() < 1e-12,
            "released after the hold time"
        );
        t.press(Key::Faster, t0);
        t.press(key_for('W').expect("upper case works"), t0);
        assert!((t.action(t0, 0.1).delta_position_m.x - 0.015).abs() < 1e-12);
    }

    #[test]
    fn episodes_and_the_emergency_stop() {
        let t0 = Instant::now();
        let mut t = Teleop::new(0.1, 0.5, Duration::from_millis(200));
        assert_eq!(t.press(Key::StopSuccess, t0), None, "nothing to stop yet");
        assert_eq!(t.press(Key::Start, t0), Some(EpisodeEvent::Started));
        t.press(key_for('c').expect("mapped"), t0);
        t.press(key_for('f').expect("mapped"), t0);
        assert_eq!(t.press(Key::EmergencyStop, t0), Some(EpisodeEvent::EmergencyStop));
        let a = t.action(t0, 0.1);
        assert!(
            a.delta_position_m.norm() < 1e-12 && (a.gripper - 1.0).abs() < 1e-12,
            "stopped: no motion, gripper kept"
        );
        t.press(key_for('f').expect("mapped"), t0);
        assert!(
            t.action(t0, 0.1).delta_position_m.norm() < 1e-12,
            "motion keys do nothing while stopped"
        );
        assert_eq!(t.press(Key::Start, t0), Some(EpisodeEvent::Started));
        assert_eq!(t.press(Key::StopFailure, t0), Some(EpisodeEvent::Finished { success: false }));
        assert_eq!(t.press(Key::Start, t0), Some(EpisodeEvent::Started));
        assert_eq!(t.press(Key::Discard, t0), Some(EpisodeEvent::Discarded));
        assert_eq!(t.press(Key::Quit, t0), Some(EpisodeEvent::Quit));
    }
}
