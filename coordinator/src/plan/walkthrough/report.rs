//! The walkthrough section of `report.json`: the split tree (Figure 6a) and the pixels ray
//! traced per frame by reason (Table 1), built from the plan state alone.

use super::WalkState;

/// The report of one walkthrough job (being written: Null until built).
pub fn plan_report(_state: &WalkState) -> serde_json::Value {
    serde_json::Value::Null
}
