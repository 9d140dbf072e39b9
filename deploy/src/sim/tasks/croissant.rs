//! Task 4, Croissant Toasting [Kitchen]: the right arm opens the oven, pulls out the baking
//! tray, picks up the croissant from the plate and places it on the tray, pushes the tray in
//! and closes the oven. Rubric: five sequential items.

use super::{resting_on, Ctx, TaskParts};
use crate::sim::objects;
use crate::sim::world::World;

/// The door counts as open at or beyond this angle (rad, negative = opened toward the robot).
pub const DOOR_OPEN_RAD: f64 = -1.2;
/// The door counts as closed within this angle of upright (rad).
pub const DOOR_CLOSED_RAD: f64 = -0.06;
/// The tray counts as out at or beyond this slide (m).
pub const TRAY_OUT_M: f64 = -0.12;
/// The tray counts as in within this slide (m).
pub const TRAY_IN_M: f64 = -0.015;

/// Build the kitchen counter: oven (body, door, tray), a plate with the croissant.
pub fn build(ctx: &mut Ctx<'_>) -> TaskParts {
    let (_, oven_colour) = ctx.colour(7);
    let (_, plate_colour) = ctx.colour(6);
    let oven_at = ctx.place((0.5, 0.54), (-0.3, -0.24), (0.0, 0.0), 0.0);
    ctx.reserve(oven_at.translation.x - 0.05, oven_at.translation.y, 0.24);
    let body_id = 0;
    let [body, door, tray] = objects::oven(oven_at, body_id, oven_colour);
    let plate_at = ctx.place((0.3, 0.36), (-0.04, 0.02), (0.0, 0.0), 0.1);
    let plate = objects::plate("plate", "the plate", plate_at, plate_colour, false);
    let mut croissant =
        objects::croissant(plate_at * nalgebra::Isometry3::translation(0.0, 0.0, 0.014));
    let plate_id = 3;
    croissant.attach = crate::sim::objects::Attach::On {
        parent: plate_id,
        parent_from_object: nalgebra::Isometry3::new(
            nalgebra::Vector3::new(0.0, 0.0, 0.014),
            nalgebra::Vector3::z() * 0.0,
        ),
    };
    let t = ctx.pick(&[
        "Toast the croissant in the oven.",
        "Open the oven, pull out the tray, put the croissant on it, push it back and close the oven.",
        "Put the croissant from the plate into the oven on the baking tray and close the door.",
    ]);
    (
        vec![body, door, tray, plate, croissant],
        t.to_string(),
        None,
        vec![(1, 2)],
    )
}

/// The rubric flags now.
pub fn rubric(world: &World) -> Vec<bool> {
    let door = world
        .id("oven_door")
        .and_then(|d| world.joint_value(d))
        .unwrap_or(0.0);
    let tray = world
        .id("tray")
        .and_then(|t| world.joint_value(t))
        .unwrap_or(0.0);
    let on_tray = resting_on(world, "croissant", "tray");
    vec![
        door <= DOOR_OPEN_RAD,
        tray <= TRAY_OUT_M,
        on_tray,
        on_tray && tray >= TRAY_IN_M,
        on_tray && tray >= TRAY_IN_M && door >= DOOR_CLOSED_RAD,
    ]
}
