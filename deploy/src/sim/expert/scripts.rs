//! The scripted expert's plan for each of the six tasks, in the [`Driver`]'s moves (glide,
//! approach, grip, pick, place).

use super::*;

pub(super) fn headphones(d: &mut Driver) -> Step {
    let side = ArmSide::Right;
    let id = d.world_id("headphones");
    let bracket = d.world_id("bracket");
    let site = d.site(id, 0);
    let yaw = nearest_yaw(yaw_of(&d.obj_pose(id)), 0.0);
    d.pick(
        side,
        "the headphones",
        pose(site, down(yaw)),
        Vector3::new(0.0, 0.0, 0.08),
        0.2,
    )?;
    // The headband over the middle of the hook's arm, 3 cm above it.
    let Some(crate::sim::objects::Role::Hook { arm_point, .. }) =
        d.env.world.objects.get(bracket).map(|o| o.role.clone())
    else {
        return Ok(());
    };
    let arm_world = d.obj_pose(bracket) * arm_point;
    let tool = d.tool(side);
    let held_site = d.site(id, 0);
    let site_from_tool = held_site - Point3::from(tool.translation.vector);
    let goal = |dz: f64| {
        let mut t = tool;
        t.translation.vector = arm_world.coords + Vector3::new(0.0, 0.0, dz) - site_from_tool;
        t
    };
    d.subtask = "move the headphones to the bracket".to_string();
    d.go(side, goal(0.1))?;
    d.subtask = "hang the headphones on the bracket".to_string();
    d.approach(side, goal(0.03))?;
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.06)
}

pub(super) fn mouse(d: &mut Driver) -> Step {
    let side = ArmSide::Right;
    let id = d.world_id("mouse");
    let pad = d.world_id("pad");
    let site = d.site(id, 0);
    let yaw = near_rest(yaw_of(&d.obj_pose(id)) + std::f64::consts::FRAC_PI_2);
    d.pick(
        side,
        "the mouse",
        pose(site, down(yaw)),
        Vector3::new(0.0, 0.0, 0.08),
        0.1,
    )?;
    let pad_pose = d.obj_pose(pad);
    let mut target = d.obj_pose(id);
    target.translation.vector = pad_pose.translation.vector + Vector3::new(0.0, 0.0, 0.015);
    d.place(side, id, "the mouse", "onto the mouse pad", target, 0.06)
}

pub(super) fn cup(d: &mut Driver) -> Step {
    let side = ArmSide::Right;
    let id = d.world_id("cup");
    let basin = d.world_id("container");
    let trash = d.world_id("trash_can");
    let site = d.site(id, 0);
    let front = axes(-Vector3::y(), Vector3::x());
    d.pick(
        side,
        "the paper cup",
        pose(site, front),
        Vector3::new(-0.08, 0.0, 0.0),
        0.14,
    )?;
    // Over the container: the tool 4 cm to its +y side, high enough that the lip clears the rim.
    let bp = d.obj_pose(basin).translation.vector;
    let tz = d.env.world.table_z();
    let over = Point3::new(bp.x, bp.y + 0.045, tz + 0.07 + 0.09);
    d.subtask = "move the cup over the container".to_string();
    d.go(side, pose(over, front))?;
    d.subtask = "pour the water into the container".to_string();
    let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 1.9) * front;
    d.go(side, pose(over, tilt))?;
    d.wait(25)?;
    d.go(side, pose(over, front))?;
    // Over the trash can, the cup's bottom above the rim, then let go.
    let tp = d.obj_pose(trash).translation.vector;
    let mut cup_target = d.obj_pose(id);
    cup_target.translation.vector = Vector3::new(tp.x, tp.y, tz + 0.14 + 0.04);
    cup_target.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&cup_target));
    d.subtask = "move the cup over the trash can".to_string();
    let t = d.tool_for_object(side, id, &cup_target);
    d.go(side, t)?;
    d.subtask = "throw the cup into the trash can".to_string();
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.06)
}

/// Tool positions along a hinge arc of the door handle from angle `a0` to `a1`.
fn door_arc(d: &Driver, door: ObjectId, a0: f64, a1: f64, steps: usize) -> Vec<Point3<f64>> {
    let Some(Attach::Articulated(art)) = d.env.world.objects.get(door).map(|o| o.attach.clone())
    else {
        return Vec::new();
    };
    let parent = d.obj_pose(art.parent);
    let joint = parent * art.parent_from_joint;
    let site = d.env.world.objects[door]
        .grasp_sites
        .first()
        .copied()
        .unwrap_or(Point3::origin());
    (1..=steps)
        .map(|k| {
            let a = a0 + (a1 - a0) * k as f64 / steps as f64;
            joint * (Isometry3::rotation(Vector3::y() * a) * art.joint_from_part * site)
        })
        .collect()
}

pub(super) fn croissant(d: &mut Driver) -> Step {
    let side = ArmSide::Right;
    let door = d.world_id("oven_door");
    let tray = d.world_id("tray");
    let food = d.world_id("croissant");
    let handle_rot = down(0.0);
    // 1. Open the door: grasp its handle from above, swing it down along the hinge arc.
    let h = d.site(door, 0);
    d.pick(
        side,
        "the oven door handle",
        pose(h, handle_rot),
        Vector3::new(0.0, 0.0, 0.07),
        0.0,
    )?;
    d.subtask = "open the oven door".to_string();
    let a0 = d.env.world.joint_value(door).unwrap_or(0.0);
    for p in door_arc(d, door, a0, -1.45, 10) {
        d.glide(side, pose(p, handle_rot))?;
    }
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.08)?;
    // 2. Pull out the tray: grasp its handle from the front, slide it out.
    let front = axes(Vector3::z(), Vector3::x());
    let th = d.site(tray, 0);
    d.pick(
        side,
        "the baking tray handle",
        pose(th, front),
        Vector3::new(-0.08, 0.0, 0.0),
        0.0,
    )?;
    d.subtask = "pull out the baking tray".to_string();
    let out = th + Vector3::new(-0.165, 0.0, 0.0);
    d.go(side, pose(out, front))?;
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.12)?;
    // 3. Croissant from the plate onto the tray.
    let cs = d.site(food, 0);
    d.pick(
        side,
        "the croissant",
        pose(cs, down(near_rest(0.0))),
        Vector3::new(0.0, 0.0, 0.08),
        0.12,
    )?;
    let tray_pose = d.obj_pose(tray);
    let mut target = d.obj_pose(food);
    target.translation.vector = (tray_pose * Point3::new(-0.03, 0.0, 0.012)).coords;
    d.place(
        side,
        food,
        "the croissant",
        "onto the baking tray",
        target,
        0.06,
    )?;
    // 4. Push the tray in: the handle is out of the oven now, so take it from above.
    let th = d.site(tray, 0);
    let top = down(0.0);
    d.pick(
        side,
        "the baking tray handle",
        pose(th, top),
        Vector3::new(0.0, 0.0, 0.08),
        0.0,
    )?;
    d.subtask = "push the baking tray back in".to_string();
    let inside = th + Vector3::new(0.17, 0.0, 0.0);
    d.go(side, pose(inside, top))?;
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.1)?;
    // 5. Close the door: grasp the handle where it lies, swing it up.
    let h = d.site(door, 0);
    d.pick(
        side,
        "the oven door handle",
        pose(h, handle_rot),
        Vector3::new(0.0, 0.0, 0.08),
        0.0,
    )?;
    d.subtask = "close the oven door".to_string();
    let a0 = d.env.world.joint_value(door).unwrap_or(-1.45);
    for p in door_arc(d, door, a0, 0.02, 10) {
        d.glide(side, pose(p, handle_rot))?;
    }
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    let mut t = d.cmd_of(side);
    t.translation.vector += Vector3::new(-0.06, 0.0, 0.06);
    d.go(side, t)
}

pub(super) fn food_scraps(d: &mut Driver) -> Step {
    let (right, left) = (ArmSide::Right, ArmSide::Left);
    let plate = d.world_id("plate");
    let other = d.world_id("other_plate");
    let trash = d.world_id("trash_can");
    let tz = d.env.world.table_z();
    // Right arm: side grasp on the −y rim, approach +y, fingers closing vertically.
    let right_rot = axes(Vector3::z(), Vector3::y());
    let rim = d.site(plate, 0);
    d.pick(
        right,
        "the plate",
        pose(rim, right_rot),
        Vector3::new(0.0, -0.07, 0.0),
        0.16,
    )?;
    // Over the trash can, tilt to pour the scraps.
    let tp = d.obj_pose(trash).translation.vector;
    let mut over = d.obj_pose(plate);
    over.translation.vector = Vector3::new(tp.x, tp.y, tz + 0.12 + 0.1);
    d.subtask = "move the plate over the trash can".to_string();
    let t = d.tool_for_object(right, plate, &over);
    d.go(right, t)?;
    d.subtask = "empty the food scraps into the trash can".to_string();
    let mut tilted = t;
    tilted.rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -1.4) * t.rotation;
    d.go(right, tilted)?;
    d.wait(20)?;
    d.go(right, t)?;
    // Hand-over in the middle.
    let mut mid = d.obj_pose(plate);
    mid.translation.vector =
        Vector3::new(food_task::HANDOVER[0], food_task::HANDOVER[1], tz + 0.22);
    mid.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&mid));
    d.subtask = "bring the plate to the left hand".to_string();
    let t = d.tool_for_object(right, plate, &mid);
    d.go(right, t)?;
    let left_rot = axes(Vector3::z(), -Vector3::y());
    let far_rim = d.site(plate, 1);
    d.subtask = "pass the plate to the left hand".to_string();
    d.pick(
        left,
        "the plate",
        pose(far_rim, left_rot),
        Vector3::new(0.0, 0.07, 0.0),
        0.0,
    )?;
    d.grip(right, false)?;
    d.subtask = "retreat".to_string();
    let mut back = d.cmd_of(right);
    back.translation.vector += Vector3::new(-0.05, -0.08, 0.05);
    d.go(right, back)?;
    // Left arm stacks it.
    let op = d.obj_pose(other);
    let mut target = d.obj_pose(plate);
    target.translation.vector = op.translation.vector + Vector3::new(0.0, 0.0, 0.02);
    target.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&target));
    d.place(
        left,
        plate,
        "the plate",
        "on top of the other plate",
        target,
        0.06,
    )
}

pub(super) fn remedy(d: &mut Driver) -> Step {
    let (right, left) = (ArmSide::Right, ArmSide::Left);
    let bag = d.world_id("bag");
    let tz = d.env.world.table_z();
    // Left arm: the bag by its strap, to the centre.
    let strap = d.site(bag, 0);
    d.pick(
        left,
        "the package bag",
        pose(strap, down(0.0)),
        Vector3::new(0.0, 0.0, 0.08),
        0.1,
    )?;
    let mut target = d.obj_pose(bag);
    target.translation.vector =
        Vector3::new(remedy_task::CENTRE[0], remedy_task::CENTRE[1], tz + 0.01);
    target.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&target));
    d.place(
        left,
        bag,
        "the package bag",
        "in the centre of the table",
        target,
        0.05,
    )?;
    let mut away = d.cmd_of(left);
    away.translation.vector += Vector3::new(-0.08, 0.12, 0.06);
    d.go(left, away)?;
    // Right arm: the named drug into the bag.
    let name = d.env.target().unwrap_or("drug_0").to_string();
    let drug = d.world_id(&name);
    let label = d
        .env
        .world
        .objects
        .get(drug)
        .map(|o| o.label.clone())
        .unwrap_or_default();
    let site = d.site(drug, 0);
    let yaw = nearest_yaw(yaw_of(&d.obj_pose(drug)), 0.0);
    d.pick(
        right,
        &label,
        pose(site, down(yaw)),
        Vector3::new(0.0, 0.0, 0.08),
        0.16,
    )?;
    let bp = d.obj_pose(bag);
    let mut t = d.obj_pose(drug);
    t.translation.vector = bp.translation.vector + Vector3::new(0.0, 0.0, 0.07 + 0.03);
    t.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&t));
    d.place(right, drug, &label, "into the package bag", t, 0.04)
}
