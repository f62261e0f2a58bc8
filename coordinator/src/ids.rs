//! The coordinator's identifiers, one type each, so a task id cannot be passed where a job id
//! is wanted. On the wire and in the journal they are plain strings (`#[serde(transparent)]`,
//! so journals written before these types read unchanged); `crate::convert` maps them.
//! Each borrows as `str`, so maps keyed by an id are looked up with the `&str` a request
//! carries.

use std::borrow::Borrow;
use std::fmt;

use serde::{Deserialize, Serialize};

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Clone, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(transparent)]
        pub struct $name(String);

        impl $name {
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl From<String> for $name {
            fn from(id: String) -> Self {
                $name(id)
            }
        }

        impl From<&str> for $name {
            fn from(id: &str) -> Self {
                $name(id.to_string())
            }
        }

        impl From<$name> for String {
            fn from(id: $name) -> String {
                id.0
            }
        }

        impl Borrow<str> for $name {
            fn borrow(&self) -> &str {
                &self.0
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }

        impl PartialEq<str> for $name {
            fn eq(&self, other: &str) -> bool {
                self.0 == other
            }
        }

        impl PartialEq<String> for $name {
            fn eq(&self, other: &String) -> bool {
                &self.0 == other
            }
        }

        impl PartialEq<&str> for $name {
            fn eq(&self, other: &&str) -> bool {
                self.0 == *other
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }
    };
}

id_type!(
    /// A job: `job-<submission number>-<boot>`.
    JobId
);
id_type!(
    /// A task of a job.
    TaskId
);
id_type!(
    /// A registered worker (kept across its re-registrations and coordinator restarts).
    WorkerId
);
id_type!(
    /// One lease of a task to a worker; a new attempt gets a new lease.
    LeaseId
);

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    #[test]
    fn ids_are_strings_in_the_journal_and_look_up_by_str() {
        let id = JobId::from("job-000001-ab12");
        assert_eq!(serde_json::to_string(&id).unwrap(), "\"job-000001-ab12\"");
        let back: JobId = serde_json::from_str("\"job-000001-ab12\"").unwrap();
        assert_eq!(back, id);
        let map = HashMap::from([(id.clone(), 1)]);
        assert_eq!(map.get("job-000001-ab12"), Some(&1));
        assert_eq!(map.get("job-000002-ab12"), None);
    }
}
