//! Task 6, Remedy Packaging [Pharmacy]: the left arm places the package bag in the centre of
//! the table; the right arm picks out the named drug from among the medicines and puts it into
//! the bag. Rubric: two items — the bag released within [`CENTRE_TOLERANCE_M`] of the centre
//! spot; the named drug inside the bag with no other medicine in it.

use nalgebra::Vector2;
use rand::seq::SliceRandom;
use rand::Rng;

use super::{Ctx, TaskParts, PALETTE};
use crate::sim::objects;
use crate::sim::robot::ArmSide;
use crate::sim::world::{World, WorldEvent};

/// The centre spot of the table where the bag goes (x, y).
pub const CENTRE: [f64; 2] = [0.42, 0.0];
/// How close the bag's centre must be to [`CENTRE`], m.
pub const CENTRE_TOLERANCE_M: f64 = 0.07;
/// Names of the medicines.
pub const DRUGS: [&str; 6] = [
    "ibuprofen",
    "aspirin",
    "vitamin C",
    "cough syrup",
    "antacid",
    "allergy pills",
];

/// Build the pharmacy counter: the package bag, 4–5 medicine boxes (one the remedy).
pub fn build(ctx: &mut Ctx<'_>) -> TaskParts {
    let (_, bag_colour) = ctx.colour(6);
    let bag = objects::package_bag(
        ctx.place((0.36, 0.44), (0.22, 0.3), (0.0, 0.0), 0.1),
        bag_colour,
    );
    ctx.reserve(CENTRE[0], CENTRE[1], 0.11);
    let n = ctx.rng.gen_range(4..=5);
    let mut names: Vec<usize> = (0..DRUGS.len()).collect();
    names.shuffle(ctx.rng);
    let mut colours: Vec<usize> = (0..PALETTE.len()).collect();
    colours.shuffle(ctx.rng);
    let target_k = ctx.rng.gen_range(0..n);
    let mut objs = vec![bag];
    let mut target_label = String::new();
    for k in 0..n {
        let (cname, colour) = PALETTE[colours[k]];
        let drug = DRUGS[names[k]];
        let label = format!("the {cname} {drug} box");
        let at = ctx.place((0.31, 0.47), (-0.33, -0.08), (-0.5, 0.5), 0.05);
        if k == target_k {
            target_label = format!("the {drug} ({cname} box)");
        }
        objs.push(objects::medicine_box(
            &format!("drug_{k}"),
            &label,
            at,
            colour,
        ));
    }
    let t = ctx.pick(&[
        "Place the package bag in the middle of the table and put {d} into it.",
        "Pack {d}: set the bag in the centre with the left arm, then put the remedy in with the right arm.",
        "Put the package in the centre of the table, then pick {d} and put it in the package.",
    ]);
    (
        objs,
        t.replace("{d}", &target_label),
        Some(format!("drug_{target_k}")),
        Vec::new(),
    )
}

/// The rubric flags now.
pub fn rubric(world: &World, target: Option<&str>) -> Vec<bool> {
    let Some(bag) = world.id("bag") else {
        return vec![false, false];
    };
    let lifted_by_left = world.events.iter().any(
        |e| matches!(e, WorldEvent::Grasped { object, side: ArmSide::Left, .. } if *object == bag),
    );
    let p = world.objects[bag].world_from_object.translation.vector;
    let centred =
        (Vector2::new(p.x, p.y) - Vector2::new(CENTRE[0], CENTRE[1])).norm() <= CENTRE_TOLERANCE_M;
    let placed =
        lifted_by_left && centred && world.holder(bag).is_none() && world.parent(bag).is_none();
    let target_id = target.and_then(|t| world.id(t));
    let inside = |id: usize| world.is_within(id, bag) && world.holder(id).is_none();
    let target_in = target_id.is_some_and(inside);
    let wrong_in = world.objects.iter().enumerate().any(|(id, o)| {
        o.name.starts_with("drug_") && Some(id) != target_id && world.is_within(id, bag)
    });
    vec![placed, target_in && !wrong_in]
}
