//! A command's hooks with the loop drawn in a live view: every step's frame, arm, action,
//! command and timings, holds when they start, and the operator's stops.

use std::sync::Arc;

use super::{Frame, Level, StepView, View};
use crate::control::runtime::{
    self, Directive, Finished, Hooks, Link, RealTime, RuntimeError, Tick,
};
use crate::control::{Actor, ControlStep, OutputSettings};
use crate::ros::RosLink;

/// A command's hooks with every step drawn in a view: what the loop did (the frame, the arm, the
/// action and the command, the timings), holds when they start, and the operator's stops.
pub struct Viewed<'a, H> {
    inner: &'a mut H,
    view: &'a View,
    steps: u64,
    last_tick: Option<std::time::Instant>,
    holding: Option<&'static str>,
    object: Option<[f64; 3]>,
}

impl<'a, H> Viewed<'a, H> {
    pub fn new(inner: &'a mut H, view: &'a View) -> Viewed<'a, H> {
        Viewed { inner, view, steps: 0, last_tick: None, holding: None, object: None }
    }
}

/// [`runtime::run`] with its steps drawn in `view`, when there is one.
pub fn run_viewed<'l, A: Actor, H: Hooks<A, RealTime<'l>>>(
    control: &mut ControlStep<A>,
    link: &'l RosLink,
    out: &OutputSettings,
    hooks: &mut H,
    max_steps: Option<u64>,
    view: Option<&View>,
) -> Result<Finished, RuntimeError<H::Error>> {
    match view {
        Some(view) => runtime::run(control, link, out, &mut Viewed::new(hooks, view), max_steps),
        None => runtime::run(control, link, out, hooks, max_steps),
    }
}

impl<A: Actor, L: Link, H: Hooks<A, L>> Hooks<A, L> for Viewed<'_, H> {
    type Error = H::Error;

    fn before_step(
        &mut self,
        now: std::time::Instant,
        actor: &mut A,
        link: &mut L,
    ) -> Result<Directive, H::Error> {
        let directive = self.inner.before_step(now, actor, link)?;
        let said = match directive {
            Directive::EmergencyStop => Some((Level::Error, "EMERGENCY STOP by the operator")),
            Directive::Resume => Some((Level::Info, "emergency stop released by the operator")),
            Directive::Quit => Some((Level::Info, "the operator quit")),
            Directive::Continue => None,
        };
        if let Some((level, text)) = said {
            self.view.event(link.now().wall_ns, level, text);
        }
        self.object = link.object_position();
        Ok(directive)
    }

    fn after_step(&mut self, tick: &Tick<'_>) -> Result<(), H::Error> {
        self.inner.after_step(tick)?;
        let o = tick.output;
        // A hold is news when it starts or changes; the same one every step is not.
        let key = o.hold.as_ref().map(crate::control::Hold::key);
        let hold = match (&o.hold, key != self.holding) {
            (Some(h), true) => Some((h.key(), h.to_string())),
            _ => None,
        };
        self.holding = key;
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        let moving = o.hold.is_none();
        self.view.step(StepView {
            step: self.steps,
            stamp_ns: tick.stamp_ns,
            frame: tick.image.map(|i| Frame::Live(Arc::clone(i))),
            joints: o.joints,
            // The step's output carries the joints, not the knuckle: the live view draws the
            // commanded gripper, the recorded one the measured.
            gripper: None,
            object: self.object,
            action: o.action,
            command: moving.then_some((
                o.command.linear_m_s,
                o.command.angular_rad_s,
                o.command.gripper,
            )),
            clamps: o.command.clamps,
            hold,
            image_age_ms: o.image_age.map(ms),
            inference_ms: o.inference.map(ms),
            period_ms: self.last_tick.map(|t| ms(tick.now.saturating_duration_since(t))),
        });
        self.last_tick = Some(tick.now);
        self.steps += 1;
        Ok(())
    }
}
