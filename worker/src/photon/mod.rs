//! Density-estimation photon tracing on a dense mesh with temporal photon collection (being written).
