//! Task 1, Headphones Hanging [Office]: the right arm picks up the headphones from the desk and
//! hangs them on the bracket. Rubric: one item.

use super::{resting_on, Ctx, TaskParts};
use crate::sim::objects;
use crate::sim::world::World;

/// Build the office desk: headphones, the hook bracket, a laptop.
pub fn build(ctx: &mut Ctx<'_>) -> TaskParts {
    let (cname, colour) = ctx.colour(7);
    let laptop = objects::laptop(ctx.place((0.6, 0.66), (0.1, 0.2), (0.0, 0.0), 0.16));
    let bracket = objects::hook_bracket(
        ctx.place((0.45, 0.5), (-0.34, -0.26), (-0.15, 0.15), 0.09),
        0.25,
    );
    let head = objects::headphones(
        ctx.place((0.33, 0.42), (-0.14, -0.03), (-0.4, 0.4), 0.11),
        colour,
    );
    let verb = ctx.pick(&[
        "Hang the {c} headphones on the bracket.",
        "Pick up the headphones and hang them on the hook.",
        "Put the {c} headphones on the headphone stand.",
        "Use your right arm to hang the headphones on the bracket.",
    ]);
    (
        vec![bracket, head, laptop],
        verb.replace("{c}", cname),
        None,
        Vec::new(),
    )
}

/// The rubric flags now.
pub fn rubric(world: &World) -> Vec<bool> {
    vec![resting_on(world, "headphones", "bracket")]
}
