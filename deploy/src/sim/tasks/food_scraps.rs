//! Task 5, Food Scraps Cleaning [Dining Table]: the right arm picks up the plate with food
//! scraps and pours them into the trash can, passes the plate to the left arm, which places it
//! on top of the other plate. Rubric: three sequential items.

use super::{resting_on, Ctx, TaskParts};
use crate::sim::objects;
use crate::sim::robot::ArmSide;
use crate::sim::world::{World, WorldEvent};

/// Where (x, y) the right arm hands the plate to the left.
pub const HANDOVER: [f64; 2] = [0.38, 0.06];

/// Least fraction of the scraps that must go into the trash can.
pub const MIN_EMPTIED: f64 = 0.8;

/// Build the dining table: the plate with scraps, the trash can, the other plate.
pub fn build(ctx: &mut Ctx<'_>) -> TaskParts {
    let (_, plate_colour) = ctx.colour(6);
    let (_, other_colour) = ctx.colour(6);
    let (_, trash_colour) = ctx.colour(7);
    let trash = objects::round_container(
        "trash_can",
        "the trash can",
        ctx.place((0.5, 0.55), (-0.06, 0.0), (0.0, 0.0), 0.1),
        0.075,
        0.12,
        trash_colour,
    );
    let dirty = objects::plate(
        "plate",
        "the plate with food scraps",
        ctx.place((0.3, 0.35), (-0.24, -0.18), (0.0, 0.0), 0.1),
        plate_colour,
        true,
    );
    let other = objects::plate(
        "other_plate",
        "the other plate",
        ctx.place((0.3, 0.36), (0.18, 0.24), (0.0, 0.0), 0.1),
        other_colour,
        false,
    );
    ctx.reserve(HANDOVER[0], HANDOVER[1], 0.1);
    let t = ctx.pick(&[
        "Empty the food scraps into the trash can, pass the plate to the left hand and stack it on the other plate.",
        "Clean the plate: pour the scraps into the trash, hand it over, and put it on the other plate.",
        "Dump the leftovers in the bin, then stack the plate on the other one using the left arm.",
    ]);
    (vec![trash, dirty, other], t.to_string(), None, Vec::new())
}

/// The rubric flags now.
pub fn rubric(world: &World) -> Vec<bool> {
    let emptied = match (world.id("plate"), world.id("trash_can")) {
        (Some(p), Some(t)) => world.poured_into(p, t) >= MIN_EMPTIED,
        _ => false,
    };
    let plate = world.id("plate");
    let passed = world.events.iter().any(|e| {
        matches!(e, WorldEvent::HandedOver { object, from: ArmSide::Right, to: ArmSide::Left, .. } if Some(*object) == plate)
    });
    vec![emptied, passed, resting_on(world, "plate", "other_plate")]
}
