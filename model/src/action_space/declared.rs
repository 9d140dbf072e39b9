//! Embodiments declared in data rather than in code: a name and the unified dimensions the
//! robot realises (a 4-D arm of xyz + gripper realises `right_arm_pose.x/y/z` and
//! `right_gripper`). A [`Declared`] is `Copy` like the built-ins (its name is interned once
//! per process) and its string form, `name[6-8,13]`, carries the whole declaration, so
//! normalisation statistics and policy exports keyed by it need nothing else to be read.

use super::{ActionSpaceError, Embodiment, ACTION_DIM, GROUPS};
use std::collections::BTreeSet;
use std::sync::Mutex;

const _: () = assert!(ACTION_DIM <= 32, "a Declared mask is a u32");

/// Longest declared name, characters.
pub const MAX_NAME_LEN: usize = 48;

/// An embodiment declared in data: its name and the unified dimensions it realises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Declared {
    name: &'static str,
    mask: u32,
}

static NAMES: Mutex<BTreeSet<&'static str>> = Mutex::new(BTreeSet::new());

/// The process-wide copy of `name` (leaked once per distinct name, so bounded by the number of
/// embodiments a process meets).
fn intern(name: &str) -> &'static str {
    let mut names = NAMES.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(&n) = names.get(name) {
        return n;
    }
    let leaked: &'static str = Box::leak(name.to_string().into_boxed_str());
    names.insert(leaked);
    leaked
}

fn bad(what: String) -> ActionSpaceError {
    ActionSpaceError::Declaration { what }
}

impl Declared {
    /// Declare `name` realising `dims` (unified indices; order and repeats do not matter).
    pub fn new(name: &str, dims: &[usize]) -> Result<Declared, ActionSpaceError> {
        if name.is_empty() || name.len() > MAX_NAME_LEN {
            return Err(bad(format!(
                "name {name:?}: want 1..={MAX_NAME_LEN} characters"
            )));
        }
        if !name.starts_with(|c: char| c.is_ascii_lowercase())
            || !name
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
        {
            return Err(bad(format!(
                "name {name:?}: lowercase ASCII letters, digits and '_', starting with a letter"
            )));
        }
        if Embodiment::ALL.iter().any(|e| e.name() == name) {
            return Err(bad(format!("name {name:?} is a built-in embodiment's")));
        }
        if dims.is_empty() {
            return Err(bad(format!("{name:?} realises no dimension")));
        }
        let mut mask = 0u32;
        for &d in dims {
            if d >= ACTION_DIM {
                return Err(bad(format!(
                    "{name:?}: dimension {d} outside the unified layout 0..{ACTION_DIM}"
                )));
            }
            mask |= 1 << d;
        }
        Ok(Declared {
            name: intern(name),
            mask,
        })
    }

    /// Parse the string form `name[6-8,13]` ([`Declared::key`]).
    pub fn parse(key: &str) -> Result<Declared, ActionSpaceError> {
        let (name, rest) = key.split_once('[').ok_or_else(|| {
            bad(format!(
                "key {key:?}: want name[dims], e.g. toy_arm[6-8,13]"
            ))
        })?;
        let list = rest
            .strip_suffix(']')
            .ok_or_else(|| bad(format!("key {key:?}: no closing ']'")))?;
        let num = |s: &str| {
            s.trim()
                .parse::<usize>()
                .map_err(|_| bad(format!("key {key:?}: {s:?} is not a dimension")))
        };
        let mut dims = Vec::new();
        for part in list.split(',') {
            match part.split_once('-') {
                Some((a, b)) => {
                    let (a, b) = (num(a)?, num(b)?);
                    if a > b || b >= ACTION_DIM {
                        return Err(bad(format!("key {key:?}: range {part:?}")));
                    }
                    dims.extend(a..=b);
                }
                None => dims.push(num(part)?),
            }
        }
        Declared::new(name, &dims)
    }

    /// The declared name.
    pub fn name(self) -> &'static str {
        self.name
    }

    /// The realised unified dimensions, ascending.
    pub fn dims(self) -> Vec<usize> {
        (0..ACTION_DIM)
            .filter(|&d| self.mask & (1 << d) != 0)
            .collect()
    }

    /// The realised-dimension mask.
    pub fn mask(self) -> [bool; ACTION_DIM] {
        std::array::from_fn(|d| self.mask & (1 << d) != 0)
    }

    /// The string form: the name, then the realised dimensions as ranges (`toy_arm[6-8,13]`).
    pub fn key(self) -> String {
        let dims = self.dims();
        let mut parts = Vec::new();
        let mut i = 0;
        while i < dims.len() {
            let mut j = i;
            while j + 1 < dims.len() && dims[j + 1] == dims[j] + 1 {
                j += 1;
            }
            parts.push(if j > i {
                format!("{}-{}", dims[i], dims[j])
            } else {
                dims[i].to_string()
            });
            i = j + 1;
        }
        format!("{}[{}]", self.name, parts.join(","))
    }
}

const POSE_AXES: [&str; 6] = ["x", "y", "z", "rx", "ry", "rz"];
const HAND_JOINTS: [&str; 6] = ["thumb_rot", "thumb", "index", "middle", "ring", "pinky"];

/// The name of unified dimension `d`: `right_arm_pose.x`, `left_gripper`, `right_hand.index`,
/// `reserved.2`; `None` outside the layout.
pub fn slot_name(d: usize) -> Option<String> {
    let g = GROUPS.iter().find(|g| g.range().contains(&d))?;
    let k = d - g.start;
    Some(match g.name {
        n if n.ends_with("_pose") => format!("{n}.{}", POSE_AXES[k]),
        n if n.ends_with("_hand") => format!("{n}.{}", HAND_JOINTS[k]),
        n if g.len == 1 => n.to_string(),
        n => format!("{n}.{k}"),
    })
}

/// The unified dimension named `slot` ([`slot_name`]'s names, or the index itself).
pub fn slot_index(slot: &str) -> Option<usize> {
    if let Ok(d) = slot.parse::<usize>() {
        return (d < ACTION_DIM).then_some(d);
    }
    (0..ACTION_DIM).find(|&d| slot_name(d).as_deref() == Some(slot))
}

impl serde::Serialize for Embodiment {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Embodiment::Declared(d) => s.serialize_str(&d.key()),
            e => s.serialize_str(e.name()),
        }
    }
}

struct EmbodimentVisitor;

impl serde::de::Visitor<'_> for EmbodimentVisitor {
    type Value = Embodiment;

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("an embodiment: a built-in's name or a declared name[dims]")
    }

    fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Embodiment, E> {
        if let Some(e) = Embodiment::ALL.into_iter().find(|e| e.name() == v) {
            return Ok(e);
        }
        if !v.contains('[') {
            let names: Vec<&str> = Embodiment::ALL.iter().map(|e| e.name()).collect();
            return Err(E::custom(format!(
                "unknown embodiment {v:?}: one of {names:?} or a declared name[dims]"
            )));
        }
        Declared::parse(v)
            .map(Embodiment::Declared)
            .map_err(E::custom)
    }
}

impl<'de> serde::Deserialize<'de> for Embodiment {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Embodiment, D::Error> {
        d.deserialize_str(EmbodimentVisitor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_round_trips_and_serde_matches_builtins() {
        let e = Embodiment::declare("toy_arm", &[13, 6, 7, 8]).unwrap();
        assert_eq!(e.key(), "toy_arm[6-8,13]");
        assert_eq!(Embodiment::from_name("toy_arm[6-8,13]"), Some(e));
        let json = serde_json::to_string(&vec![e, Embodiment::G1Gripper]).unwrap();
        assert_eq!(json, r#"["toy_arm[6-8,13]","g1_gripper"]"#);
        let back: Vec<Embodiment> = serde_json::from_str(&json).unwrap();
        assert_eq!(back, vec![e, Embodiment::G1Gripper]);
        assert_eq!(e.mask().iter().filter(|m| **m).count(), 4);
        let map: std::collections::BTreeMap<Embodiment, u8> = [(e, 1)].into();
        let js = serde_json::to_string(&map).unwrap();
        let m2: std::collections::BTreeMap<Embodiment, u8> = serde_json::from_str(&js).unwrap();
        assert_eq!(map, m2);
    }

    #[test]
    fn bad_declarations_are_refused() {
        assert!(Embodiment::declare("g1_gripper", &[0]).is_err());
        assert!(Embodiment::declare("Toy", &[0]).is_err());
        assert!(Embodiment::declare("toy", &[]).is_err());
        assert!(Embodiment::declare("toy", &[32]).is_err());
        assert!(Declared::parse("toy[3-1]").is_err());
        assert!(serde_json::from_str::<Embodiment>("\"nope\"").is_err());
    }

    #[test]
    fn slots_name_every_dimension() {
        assert_eq!(slot_name(6).as_deref(), Some("right_arm_pose.x"));
        assert_eq!(slot_name(13).as_deref(), Some("right_gripper"));
        assert_eq!(slot_name(16).as_deref(), Some("left_hand.index"));
        for d in 0..ACTION_DIM {
            assert_eq!(slot_index(&slot_name(d).unwrap()), Some(d));
        }
        assert_eq!(slot_index("nope"), None);
    }
}
