//! Who may do what through the coordinator's API. The caller's name comes from the key its
//! request arrived on ([`joyra_wire::Keys::api_as`]); with TLS and the access control that
//! `joyra keys cluster` writes, zenoh lets a client certificate query only the key of its
//! own name, so the name is authenticated (on plain zenoh it is only claimed). Anyone who
//! reaches the API may submit and read status; a job's `cancel` and `logs` belong to its
//! submitter and to the admins.

/// The API's access rules.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Access {
    /// Users who may cancel and read every job (`joyra coordinator --admin NAME`).
    pub admins: Vec<String>,
}

impl Access {
    /// Whether `caller` may cancel or read the logs of a job submitted by `submitter`:
    /// `Err` says why not, naming both.
    pub fn may_manage(
        &self,
        what: &str,
        job: &str,
        caller: Option<&str>,
        submitter: Option<&str>,
    ) -> Result<(), String> {
        let admin = caller.is_some_and(|c| self.admins.iter().any(|a| a == c));
        if admin
            || (caller.is_some() && caller == submitter)
            || (caller.is_none() && submitter.is_none())
        {
            return Ok(());
        }
        Err(format!(
            "{what} {job}: refused for {}; the job belongs to {} (and the admins {:?})",
            caller.map_or("an anonymous caller".to_string(), |c| format!("user {c:?}")),
            submitter.map_or("no user (submitted locally)".to_string(), |s| format!(
                "{s:?}"
            )),
            self.admins
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn owners_and_admins_manage_others_do_not() {
        let a = Access {
            admins: vec!["root".into()],
        };
        assert!(a
            .may_manage("cancel", "j-1", Some("alice"), Some("alice"))
            .is_ok());
        assert!(a
            .may_manage("cancel", "j-1", Some("root"), Some("alice"))
            .is_ok());
        assert!(a.may_manage("logs", "j-1", None, None).is_ok());
        let why = a
            .may_manage("cancel", "j-1", Some("bob"), Some("alice"))
            .unwrap_err();
        assert!(
            why.contains("user \"bob\"") && why.contains("belongs to \"alice\""),
            "{why}"
        );
        assert!(a.may_manage("logs", "j-1", None, Some("alice")).is_err());
        assert!(a.may_manage("logs", "j-1", Some("alice"), None).is_err());
    }
}
