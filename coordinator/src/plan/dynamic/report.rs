//! The dynamic section of `report.json`: photons per segment, temporal windows (Table 2) and
//! the AQM per photon doubling (Figure 8b), built from the plan state alone.

use super::DynamicState;

/// The report of one dynamic job (being written: Null until built).
pub fn plan_report(_state: &DynamicState) -> serde_json::Value {
    serde_json::Value::Null
}
