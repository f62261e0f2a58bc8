//! The Animation Quality Metric (being written).
