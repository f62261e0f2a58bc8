//! Wavefront OBJ/MTL loader (being written).
use std::path::Path;

use crate::scene::{LoadOptions, Scene};

pub fn load(path: &Path, _options: &LoadOptions) -> crate::Result<Scene> {
    Err(crate::Error::scene(path, "OBJ loading is not built yet"))
}
