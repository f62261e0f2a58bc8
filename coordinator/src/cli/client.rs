//! The client subcommands: `run`, `submit`, `watch`, `status`, `cancel`, `workers` (being written).

macro_rules! not_built {
    ($($args:ident => $f:ident),* $(,)?) => {$(
        #[derive(Debug, clap::Args)]
        pub struct $args {}
        pub fn $f(_args: $args) -> anyhow::Result<()> {
            anyhow::bail!(concat!("`glimpse ", stringify!($f), "` is not built yet"))
        }
    )*};
}

not_built!(
    RunArgs => run_local,
    SubmitArgs => submit,
    WatchArgs => watch,
    StatusArgs => status,
    CancelArgs => cancel,
    WorkersArgs => workers,
);
