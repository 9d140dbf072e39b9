//! Task 2, Mouse Picking and Placing [Office]: the right arm picks up the mouse from the desk
//! and places it on the mouse pad. Rubric: one item.

use super::{resting_on, Ctx, TaskParts};
use crate::sim::objects;
use crate::sim::world::World;

/// Build the office desk: mouse, pad, a laptop.
pub fn build(ctx: &mut Ctx<'_>) -> TaskParts {
    let (cname, colour) = ctx.colour(6);
    let (_, pad_colour) = ctx.colour(2);
    let laptop = objects::laptop(ctx.place((0.6, 0.66), (0.05, 0.2), (0.0, 0.0), 0.16));
    let pad = objects::mouse_pad(
        ctx.place((0.4, 0.47), (-0.33, -0.24), (-0.3, 0.3), 0.13),
        pad_colour,
    );
    let mouse = objects::mouse(
        ctx.place((0.32, 0.42), (-0.12, 0.0), (-0.6, 0.6), 0.05),
        colour,
    );
    let t = ctx.pick(&[
        "Put the {c} mouse on the mouse pad.",
        "Pick up the mouse and place it on the pad.",
        "Move the computer mouse onto the mouse pad.",
        "Use your right arm to place the mouse on the mouse pad.",
    ]);
    (
        vec![pad, mouse, laptop],
        t.replace("{c}", cname),
        None,
        Vec::new(),
    )
}

/// The rubric flags now.
pub fn rubric(world: &World) -> Vec<bool> {
    vec![resting_on(world, "mouse", "pad")]
}
