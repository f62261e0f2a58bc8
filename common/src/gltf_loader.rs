//! glTF 2.0 loader (being written).
use std::path::Path;

use crate::scene::{LoadOptions, Scene};

pub fn load(path: &Path, _options: &LoadOptions) -> crate::Result<Scene> {
    Err(crate::Error::scene(path, "glTF loading is not built yet"))
}
