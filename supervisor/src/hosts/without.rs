//! A rig built without the `hosts` feature: no Zenoh, no link, and `[hosts]` refused. `rig
//! check` refuses a `[hosts]` scenario first, naming the build command
//! ([`super::BUILD_WITH_HOSTS`]); here [`remote::Remote::connect`] and [`node::serve`] say the
//! same. A `Remote` cannot be made (it holds an `Infallible`), so what the run does with one
//! is compiled and never reached, and nothing else in the supervisor needs to know which build
//! it is.

/// `rig node` on a build without the feature.
pub mod node {
    use anyhow::{Result, bail};

    use super::super::{BUILD_WITH_HOSTS, NodeOptions};

    /// Refuses: this build cannot serve runs for a supervisor elsewhere.
    pub fn serve(opts: &NodeOptions) -> Result<()> {
        bail!(
            "rig node --name {}: this rig was built without runs across hosts; build it with `{BUILD_WITH_HOSTS}`",
            opts.name
        )
    }
}

/// The supervisor's side of a remote host, on a build without the feature.
pub mod remote {
    use std::convert::Infallible;
    use std::path::Path;
    use std::process::ExitStatus;
    use std::time::Duration;

    use anyhow::{Result, bail};

    use rig::config::{HostsConfig, Mode, RemoteHost};
    use rig::msg::ProcessKind;

    use super::super::BUILD_WITH_HOSTS;

    /// A remote host of the run: never made on this build.
    #[derive(Debug)]
    pub struct Remote {
        /// The host as `[[hosts.remote]]` gives it.
        pub host: RemoteHost,
        /// The host's processes and their process ids there.
        pub pids: Vec<(ProcessKind, u32)>,
        /// Remarks for the run's summary.
        pub notes: Vec<String>,
        never: Infallible,
    }

    impl Remote {
        /// Refuses: this build has no link to another host.
        pub fn connect(hosts: &HostsConfig, _run: &str, _fifo: Option<i32>) -> Result<Self> {
            let names: Vec<&str> = hosts.remote.iter().map(|h| h.name.as_str()).collect();
            bail!(
                "[hosts] (host {names:?}): this rig was built without runs across hosts; build it with `{BUILD_WITH_HOSTS}`"
            )
        }

        /// Unreachable: no `Remote` exists on this build.
        pub fn start(
            &mut self,
            _prefix: &str,
            _scenario: &str,
            _mode: Mode,
            _hosts: &HostsConfig,
            _fifo: Option<i32>,
        ) -> Result<()> {
            match self.never {}
        }

        /// Unreachable: no `Remote` exists on this build.
        pub fn lost(&self) -> bool {
            match self.never {}
        }

        /// Unreachable: no `Remote` exists on this build.
        pub fn exit_of(&self, _kind: ProcessKind) -> Option<(ExitStatus, String)> {
            match self.never {}
        }

        /// Unreachable: no `Remote` exists on this build.
        pub fn kill(&self, _kind: ProcessKind) {
            match self.never {}
        }

        /// Unreachable: no `Remote` exists on this build.
        pub fn summary(&self) -> crate::summary::HostLink {
            match self.never {}
        }

        /// Unreachable: no `Remote` exists on this build.
        pub fn describe(&self) -> String {
            match self.never {}
        }

        /// Unreachable: no `Remote` exists on this build.
        pub fn collect_files(&self, _run_dir: &Path, _timeout: Duration) -> Vec<String> {
            match self.never {}
        }
    }
}
