//! `lift`: a soft, sandbag-like block on a plate; success when it is held at least 10 cm above
//! the plate for 1 s.

use mujoco_rs::prelude::*;
use nalgebra::Vector3;

use super::{ExpertView, FreeBody, Reach, Scenario, SplitMix};
use crate::sim::{Data, SimError};
use crate::spaces::Action;

/// Height the bag must clear above the plate's top, and for how long.
pub const LIFT_HEIGHT_M: f64 = 0.10;
pub const LIFT_HOLD_S: f64 = 1.0;
const PLATE_HALF_HEIGHT_M: f64 = 0.005;
const BAG_HALF_M: [f64; 3] = [0.022, 0.03, 0.022];

#[derive(Default)]
pub struct Lift {
    bag: FreeBody,
    plate: FreeBody,
    reach: Reach,
    /// Where the hand was when the lift began.
    lift_from: Option<Vector3<f64>>,
}

impl Scenario for Lift {
    fn mjcf(&self) -> String {
        let [bx, by, bz] = BAG_HALF_M;
        format!(
            r#"<body name="plate" pos="0.45 0.13 0.005"><freejoint name="plate_free"/>
  <geom name="plate" type="cylinder" size="0.09 {PLATE_HALF_HEIGHT_M}" mass="0.8" rgba="0.92 0.92 0.9 1"/></body>
<body name="bag" pos="0.45 0.13 0.04"><freejoint name="bag_free"/>
  <geom name="bag" group="2" type="box" size="{bx} {by} {bz}" mass="0.15" rgba="0.75 0.6 0.3 1" friction="1.5 0.01 0.001" solref="0.02 1" solimp="0.8 0.95 0.005"/></body>
"#
        )
    }

    fn bind(&mut self, model: &MjModel) -> Result<(), SimError> {
        self.bag = FreeBody::bind(model, "bag")?;
        self.plate = FreeBody::bind(model, "plate")?;
        Ok(())
    }

    /// Plate anywhere in a 20 x 30 cm patch under the camera, the bag on it, off-centre by up to
    /// 3 cm and turned by up to ±0.4 rad.
    fn place(&mut self, data: &mut Data, rng: &mut SplitMix) {
        let plate =
            Vector3::new(rng.around(0.48, 0.1), rng.around(0.15, 0.15), PLATE_HALF_HEIGHT_M);
        let bag = Vector3::new(
            plate.x + rng.around(0.0, 0.03),
            plate.y + rng.around(0.0, 0.03),
            2.0 * PLATE_HALF_HEIGHT_M + BAG_HALF_M[2] + 0.001,
        );
        let yaw = rng.around(0.0, 0.4);
        self.plate.set(data, plate, 0.0);
        self.bag.set(data, bag, yaw);
        self.reach = Reach::default();
        self.lift_from = None;
    }

    fn satisfied(&self, data: &Data, _gripper: f64) -> bool {
        let bottom = self.bag.position(data).z - BAG_HALF_M[2];
        let plate_top = self.plate.position(data).z + PLATE_HALF_HEIGHT_M;
        bottom - plate_top >= LIFT_HEIGHT_M
    }

    fn hold_s(&self) -> f64 {
        LIFT_HOLD_S
    }

    fn expert(&mut self, data: &Data, view: &ExpertView) -> Action {
        // Fingers across the bag's short side (its local x), just below its middle.
        let grasp = self.bag.position(data) + Vector3::new(0.0, 0.0, 0.005);
        if let Some(a) = self.reach.act(view, grasp, self.bag.yaw(data)) {
            return a;
        }
        let from = *self.lift_from.get_or_insert(view.tcp);
        Action {
            delta_position_m: view.toward(from + Vector3::new(0.0, 0.0, 0.2)),
            delta_rotation_rad: Vector3::zeros(),
            gripper: 1.0,
        }
    }

    fn object_position(&self, data: &Data) -> Vector3<f64> {
        self.bag.position(data)
    }
}
