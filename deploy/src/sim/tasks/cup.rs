//! Task 3, Cup Discarding [Tea Table]: the right arm picks up the paper cup, pours the liquid
//! into the container and throws the cup into the trash can. Rubric: one item — done when at
//! least 80 % of the water went into the container and the cup lies in the trash can.

use super::{resting_on, Ctx, TaskParts};
use crate::sim::objects;
use crate::sim::world::World;

/// Least fraction of the water that must go into the container.
pub const MIN_POURED: f64 = 0.8;

/// Build the tea table: paper cup, pouring container, trash can.
pub fn build(ctx: &mut Ctx<'_>) -> TaskParts {
    let (cname, colour) = ctx.colour(6);
    let (_, basin_colour) = ctx.colour(2);
    let (_, trash_colour) = ctx.colour(7);
    let trash = objects::round_container(
        "trash_can",
        "the trash can",
        ctx.place((0.27, 0.32), (-0.4, -0.34), (0.0, 0.0), 0.1),
        0.075,
        0.14,
        trash_colour,
    );
    let basin = objects::round_container(
        "container",
        "the container",
        ctx.place((0.42, 0.5), (-0.3, -0.22), (0.0, 0.0), 0.09),
        0.075,
        0.07,
        basin_colour,
    );
    let cup = objects::paper_cup(
        ctx.place((0.32, 0.4), (-0.12, -0.02), (0.0, 0.0), 0.05),
        colour,
    );
    let t = ctx.pick(&[
        "Pour the water from the {c} paper cup into the container, then throw the cup in the trash.",
        "Empty the paper cup into the container and discard it in the trash can.",
        "Pick up the cup, pour out the water into the container, and put the cup in the trash can.",
    ]);
    (
        vec![trash, basin, cup],
        t.replace("{c}", cname),
        None,
        Vec::new(),
    )
}

/// The rubric flags now.
pub fn rubric(world: &World) -> Vec<bool> {
    let poured = match (world.id("cup"), world.id("container")) {
        (Some(c), Some(b)) => world.poured_into(c, b) >= MIN_POURED,
        _ => false,
    };
    vec![poured && resting_on(world, "cup", "trash_can")]
}
