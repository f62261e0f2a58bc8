//! `glimpse example <scene> <dir>`: writes an example scene generated in code
//! ([`glimpse_common::example`]) as glTF and prints the path of the `.gltf` file.

use std::path::PathBuf;

use anyhow::Context;

#[derive(Debug, clap::Args)]
pub struct ExampleArgs {
    /// Which scene.
    #[arg(value_enum)]
    pub scene: ExampleScene,
    /// Directory to write `<scene>.gltf` and `<scene>.bin` into (created if needed).
    pub dir: PathBuf,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ExampleScene {
    /// The two-storey atrium of the README's walkthrough: arcades, glossy floor, mirrors, glass.
    Atrium,
    /// A small closed room with one ceiling light and every material class, for tests.
    Room,
    /// The dynamic-mode example: a room with coloured walls and a rolling ball (animated).
    RoomDynamic,
}

pub fn run(args: ExampleArgs) -> anyhow::Result<()> {
    let path = match args.scene {
        ExampleScene::Atrium => glimpse_common::example::write_atrium(&args.dir),
        ExampleScene::Room => glimpse_common::example::write_room(&args.dir),
        ExampleScene::RoomDynamic => glimpse_common::example::write_room_dynamic(&args.dir),
    }
    .with_context(|| format!("writing the example scene into {}", args.dir.display()))?;
    println!("{}", path.display());
    Ok(())
}
