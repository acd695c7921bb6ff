//! The MJCF of the stand-in cell, generated from the same DH table and calibration files the
//! real robot path uses: a UR5e built from primitives (so its forward kinematics equals
//! `robot::kinematics` exactly), a parallel gripper on `tool0`, the table, the RealSense where
//! `calib/` puts it, and the task's objects.
//!
//! Text only: no MuJoCo calls here.

use std::fmt::Write;

use nalgebra::{UnitQuaternion, Vector3};

use crate::config::CameraCalibration;
use crate::robot::kinematics::{UR5E_A, UR5E_ALPHA, UR5E_D};
use crate::spaces::JOINT_NAMES;

/// Finger travel of the gripper, per finger (fully open).
pub const FINGER_TRAVEL_M: f64 = 0.04;
/// From `tool0` to the middle of the finger pads, along the tool's z axis.
pub const TCP_OFFSET_M: f64 = 0.16;

/// The geom group of what manipulation-centricity masks: the gripper's palm and pads and the
/// objects the task moves (`group="2"` in the MJCF; MuJoCo draws groups 0–2 by default, so the
/// camera's picture is the same).
pub const MASK_GROUP: usize = 2;

/// Link masses of the UR5e (Universal Robots' published values, as in MuJoCo Menagerie).
const LINK_MASS_KG: [f64; 6] = [3.761, 8.058, 2.846, 1.37, 1.3, 0.365];
/// Per-joint actuator strength: shoulder and elbow joints are the UR5e's 150 N·m size, the wrist 28 N·m.
const MAX_TORQUE_NM: [f64; 6] = [150.0, 150.0, 150.0, 28.0, 28.0, 28.0];

fn quat_attr(q: &UnitQuaternion<f64>) -> String {
    format!("{:.9} {:.9} {:.9} {:.9}", q.w, q.i, q.j, q.k)
}

/// The arm, as nested bodies: body i turns about its z axis (joint i); its child sits at
/// Tz(dᵢ)·Tx(aᵢ)·Rx(αᵢ), which is the constant part of DH link i.
fn arm(out: &mut String) {
    let mut close = String::new();
    for i in 0..6 {
        let pos =
            if i == 0 { Vector3::zeros() } else { Vector3::new(UR5E_A[i - 1], 0.0, UR5E_D[i - 1]) };
        let quat = if i == 0 {
            UnitQuaternion::identity()
        } else {
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), UR5E_ALPHA[i - 1])
        };
        let (a, d) = (UR5E_A[i], UR5E_D[i]);
        let _ = writeln!(
            out,
            r#"<body name="link{}" pos="{} {} {}" quat="{}" gravcomp="1">"#,
            i + 1,
            pos.x,
            pos.y,
            pos.z,
            quat_attr(&quat)
        );
        let _ = writeln!(
            out,
            r#"  <joint name="{}" axis="0 0 1" range="-6.2832 6.2832"/>"#,
            JOINT_NAMES[i]
        );
        let _ = writeln!(
            out,
            r#"  <inertial pos="{} 0 {}" mass="{}" diaginertia="0.01 0.01 0.01"/>"#,
            a / 2.0,
            d / 2.0,
            LINK_MASS_KG[i]
        );
        let _ = writeln!(
            out,
            r#"  <geom class="visual" type="cylinder" size="0.045 0.06" rgba="0.3 0.5 0.8 1"/>"#
        );
        if a != 0.0 || d != 0.0 {
            let _ = writeln!(
                out,
                r#"  <geom class="visual" type="capsule" fromto="0 0 0 {a} 0 {d}" size="0.035" rgba="0.7 0.7 0.75 1"/>"#
            );
        }
        close.push_str("</body>\n");
    }
    // link6's constant part (d6 along z) ends at tool0.
    let _ = writeln!(out, r#"<site name="tool0" pos="0 0 {}"/>"#, UR5E_D[5]);
    let _ = writeln!(out, r#"<body name="gripper" pos="0 0 {}" gravcomp="1">"#, UR5E_D[5]);
    let _ =
        writeln!(out, r#"  <inertial pos="0 0 0.05" mass="0.9" diaginertia="0.002 0.002 0.002"/>"#);
    let _ = writeln!(
        out,
        r#"  <geom name="palm" type="box" pos="0 0 0.06" size="0.03 0.06 0.02" group="2" rgba="0.15 0.15 0.15 1"/>"#
    );
    for (side, sign) in [("left", 1.0), ("right", -1.0)] {
        let _ = writeln!(
            out,
            r#"  <body name="{side}_finger" pos="0 {} 0.08" gravcomp="1">"#,
            sign * 0.012
        );
        let _ = writeln!(
            out,
            r#"    <joint name="{side}_finger_joint" type="slide" axis="0 {sign} 0" range="0 {FINGER_TRAVEL_M}" damping="5"/>"#
        );
        let _ = writeln!(
            out,
            r#"    <inertial pos="0 0 0.04" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>"#
        );
        let _ = writeln!(
            out,
            r#"    <geom name="{side}_pad" type="box" pos="0 {} 0.06" size="0.012 0.006 0.025" friction="1.5 0.01 0.001" group="2" rgba="0.1 0.1 0.1 1"/>"#,
            sign * 0.006
        );
        let _ = writeln!(out, "  </body>");
    }
    let _ = writeln!(out, r#"  <site name="tcp" pos="0 0 {TCP_OFFSET_M}"/>"#);
    let _ = writeln!(out, "</body>");
    out.push_str(&close);
}

/// MuJoCo cameras look along their −z with y up; a ROS optical frame looks along +z with y
/// down: the same camera is the optical frame turned half a turn about x.
fn camera(out: &mut String, cam: &CameraCalibration) {
    let [x, y, z, w] = cam.base_from_camera_rotation_xyzw;
    let optical = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let mujoco =
        optical * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let fovy_deg = (2.0 * (f64::from(cam.height) / 2.0 / cam.fy).atan()).to_degrees();
    let [px, py, pz] = cam.base_from_camera_translation_m;
    let _ = writeln!(
        out,
        r#"<camera name="realsense" pos="{px} {py} {pz}" quat="{}" fovy="{fovy_deg:.4}"/>"#,
        quat_attr(&mujoco)
    );
}

/// The lights and the table's colour: what pre-training data varies (`sim::variation`) and
/// demos keep at the defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct Look {
    pub headlight_ambient: f64,
    pub headlight_diffuse: f64,
    pub light_position_m: [f64; 3],
    pub light_diffuse: f64,
    pub table_rgb: [f64; 3],
}

impl Default for Look {
    fn default() -> Self {
        Look {
            headlight_ambient: 0.45,
            headlight_diffuse: 0.5,
            light_position_m: [0.5, 0.0, 2.0],
            light_diffuse: 0.5,
            table_rgb: [0.62, 0.5, 0.38],
        }
    }
}

/// The whole cell with `objects` (MJCF bodies) on the table, lit and coloured as `look` says.
pub fn cell_mjcf(cam: &CameraCalibration, objects: &str, look: &Look) -> String {
    let mut out = String::new();
    let _ = write!(
        out,
        r#"<mujoco model="mcr_cell">
<compiler angle="radian" autolimits="true"/>
<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
<visual>
  <global offwidth="{w}" offheight="{h}"/>
  <quality shadowsize="0" offsamples="0"/>
  <headlight ambient="{ha} {ha} {ha}" diffuse="{hd} {hd} {hd}" specular="0 0 0"/>
</visual>
<default>
  <joint damping="1" armature="0.1"/>
  <geom friction="1 0.005 0.0001" solref="0.01 1"/>
  <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>
</default>
<worldbody>
<light pos="{lx} {ly} {lz}" dir="0 0 -1" diffuse="{ld} {ld} {ld}" castshadow="false"/>
<geom name="table" type="box" pos="0.45 0 -0.02" size="0.55 0.7 0.02" rgba="{tr} {tg} {tb} 1"/>
<geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.35 0.35 0.38 1" contype="0" conaffinity="0"/>
"#,
        w = cam.width,
        h = cam.height,
        ha = look.headlight_ambient,
        hd = look.headlight_diffuse,
        lx = look.light_position_m[0],
        ly = look.light_position_m[1],
        lz = look.light_position_m[2],
        ld = look.light_diffuse,
        tr = look.table_rgb[0],
        tg = look.table_rgb[1],
        tb = look.table_rgb[2],
    );
    camera(&mut out, cam);
    arm(&mut out);
    out.push_str(objects);
    out.push_str("</worldbody>\n<actuator>\n");
    for (name, torque) in JOINT_NAMES.iter().zip(MAX_TORQUE_NM) {
        let _ = writeln!(
            out,
            r#"<position name="{name}" joint="{name}" kp="{}" kv="{}" forcerange="-{torque} {torque}"/>"#,
            torque * 20.0,
            torque * 0.4
        );
    }
    for side in ["left", "right"] {
        let _ = writeln!(
            out,
            r#"<position name="{side}_finger" joint="{side}_finger_joint" kp="400" forcerange="-20 20" ctrlrange="-0.01 {FINGER_TRAVEL_M}"/>"#
        );
    }
    out.push_str("</actuator>\n</mujoco>\n");
    out
}
