//! Controller parameter sets, and the other files a scenario refers to. A scenario names a
//! set with `[run] params = "tuned"` (or `"paper"`, or a path to a file of its own), and its
//! `[outer]` and `[inner]` tables are laid over the set's, key by key, before anything is
//! parsed. A relative signing key file (`bridge.signing.key_file`) or reference file
//! (`reference.file`) is made absolute against the scenario's folder.
//!
//! The two shipped sets are `configs/params/paper.toml` (the paper's weights, periods and
//! PSO parameters as given) and `configs/params/tuned.toml` (ours, with the design reasoning
//! in the file). They are compiled in, so `rig run` needs no files beside the binary; one
//! set flies every scenario that names it, so no scenario carries gains of its own unless
//! it says so in its own tables (which then win, and show in the run's `config.toml`).
//! Parsing stays typed: the merged text is what every process reads, with
//! `deny_unknown_fields` and `validate()` as before.

use std::path::Path;

use anyhow::{Context, Result, anyhow, bail};

/// The paper's parameter set (`configs/params/paper.toml`).
pub const PAPER: &str = include_str!("../../configs/params/paper.toml");
/// Our tuned parameter set (`configs/params/tuned.toml`).
pub const TUNED: &str = include_str!("../../configs/params/tuned.toml");

/// The names of the shipped sets, as `[run] params` takes them.
pub const SHIPPED: [&str; 2] = ["paper", "tuned"];

/// The text of parameter set `name`: a shipped set, or a file relative to `origin`'s folder.
fn set_text(name: &str, origin: &Path) -> Result<String> {
    match name {
        "paper" => Ok(PAPER.to_owned()),
        "tuned" => Ok(TUNED.to_owned()),
        path => {
            let file = origin.parent().unwrap_or(Path::new(".")).join(path);
            std::fs::read_to_string(&file).with_context(|| {
                format!(
                    "{}: key `run.params` = {path:?}: allowed is \"paper\", \"tuned\" or a readable file ({} is not)",
                    origin.display(),
                    file.display()
                )
            })
        }
    }
}

/// Lays `over` onto `base`: tables merge key by key (recursively), anything else replaces.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Resolves what a scenario's text refers to outside itself: `[run] params` (see
/// [`resolve_params`]) and a relative `bridge.signing.key_file` or `reference.file`, made
/// absolute against `origin`'s folder so that every process reads the same file.
pub fn resolve(text: &str, origin: &Path) -> Result<String> {
    let text = extends_text(text, origin)?;
    let text = resolve_params(&text, origin)?;
    anchor_files(&text, origin)
}

/// The most files an `extends` chain may name; a longer one is taken for a cycle.
const MAX_EXTENDS: usize = 8;

/// [`resolve_extends`] on a scenario's text; text without the key, or that is not TOML, is
/// returned unchanged (the typed parser then reports the error with its position).
fn extends_text(text: &str, origin: &Path) -> Result<String> {
    let Ok(mut doc) = text.parse::<toml::Table>() else {
        return Ok(text.to_owned());
    };
    if !doc.contains_key("extends") {
        return Ok(text.to_owned());
    }
    resolve_extends(&mut doc, origin)?;
    toml::to_string(&doc).context("writing the resolved scenario")
}

/// Resolves a scenario's `extends = "<file>"`: the scenario it names (relative to `origin`'s
/// folder; its own `extends`, relative files and all, resolved against its own folder) with
/// this scenario's keys laid over it, table by table (a value or an array replaces the
/// base's); the key itself removed. A scenario then states only what differs.
pub fn resolve_extends(doc: &mut toml::Table, origin: &Path) -> Result<()> {
    extend(doc, origin, 0)
}

fn extend(doc: &mut toml::Table, origin: &Path, depth: usize) -> Result<()> {
    let Some(value) = doc.remove("extends") else {
        return Ok(());
    };
    let toml::Value::String(name) = value else {
        bail!(
            "{}: key `extends` = {value}: allowed is the path of the scenario it extends (a string)",
            origin.display()
        );
    };
    if depth >= MAX_EXTENDS {
        bail!(
            "{}: key `extends` = {name:?}: allowed is a chain of at most {MAX_EXTENDS} files \
             (is it a cycle?)",
            origin.display()
        );
    }
    let dir = origin
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let path = dir.join(&name);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "{}: key `extends` = {name:?}: reading {}",
            origin.display(),
            path.display()
        )
    })?;
    let mut base: toml::Table = text.parse().with_context(|| {
        format!(
            "{}: key `extends`: parsing {}",
            origin.display(),
            path.display()
        )
    })?;
    anchor_table(&mut base, &path)?;
    extend(&mut base, &path, depth + 1)?;
    lay_over(&mut base, std::mem::take(doc));
    *doc = base;
    Ok(())
}

/// [`merge`] for `extends`, where a table of another `kind` (a lemniscate over a helix, a
/// hover over a circle) replaces the base's whole: its keys are another variant's.
fn lay_over(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o))
                if b.get("kind")
                    .is_none_or(|kind| o.get("kind").is_none_or(|x| x == kind)) =>
            {
                lay_over(b, o);
            }
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// `bridge.signing.key_file` and `reference.file`, if relative, joined to `origin`'s folder
/// (made absolute).
/// Anything else, and text that is not TOML, is returned unchanged.
fn anchor_files(text: &str, origin: &Path) -> Result<String> {
    let Ok(mut doc) = text.parse::<toml::Table>() else {
        return Ok(text.to_owned());
    };
    if !anchor_table(&mut doc, origin)? {
        return Ok(text.to_owned());
    }
    toml::to_string(&doc).context("writing the resolved scenario")
}

/// `anchor_files` on a parsed scenario: whether a path was changed. An experiment anchors
/// its base scenarios with it, so that a case, written elsewhere, reads the base's files.
pub fn anchor_table(doc: &mut toml::Table, origin: &Path) -> Result<bool> {
    // a bare file name's folder is the working directory ("" is not a path to make absolute)
    let dir = origin
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut changed = false;
    for (section, sub, key) in [
        ("bridge", Some("signing"), "key_file"),
        ("reference", None, "file"),
    ] {
        let table = doc.get_mut(section);
        let table = match sub {
            Some(sub) => table.and_then(|t| t.get_mut(sub)),
            None => table,
        };
        if let Some(toml::Value::String(file)) = table.and_then(|t| t.get_mut(key))
            && !file.is_empty()
            && !Path::new(file.as_str()).is_absolute()
        {
            let abs = std::path::absolute(dir.join(file.as_str())).with_context(|| {
                format!("{}: key `{section}.{key}` = {file:?}", origin.display())
            })?;
            *file = abs.display().to_string();
            changed = true;
        }
    }
    Ok(changed)
}

/// Resolves `[run] params` in a scenario's text: the returned text has the set's `[outer]`
/// and `[inner]` tables with the scenario's own keys laid over them. A scenario without the
/// key is returned as it is (it must then carry every gain itself). Text that is not TOML
/// is returned as it is too, so that the typed parser reports the error with its position.
pub fn resolve_params(text: &str, origin: &Path) -> Result<String> {
    let Ok(mut doc) = text.parse::<toml::Table>() else {
        return Ok(text.to_owned());
    };
    let name = match doc.get("run").and_then(|r| r.get("params")) {
        None => return Ok(text.to_owned()),
        Some(toml::Value::String(s)) => s.clone(),
        Some(v) => bail!(
            "{}: key `run.params` = {v}: allowed is \"paper\", \"tuned\" or a file path (a string)",
            origin.display()
        ),
    };
    let set_src = set_text(&name, origin)?;
    let mut set: toml::Table = set_src
        .parse()
        .map_err(|e| anyhow!("parameter set {name:?}: {e}"))?;
    if let Some(k) = set.keys().find(|k| *k != "outer" && *k != "inner") {
        bail!("parameter set {name:?}: table `{k}`: allowed are only [outer] and [inner]");
    }
    for section in ["outer", "inner"] {
        let mut base = match set.remove(section) {
            Some(toml::Value::Table(t)) => t,
            Some(_) => bail!("parameter set {name:?}: `{section}` is not a table"),
            None => toml::Table::new(),
        };
        match doc.remove(section) {
            Some(toml::Value::Table(own)) => merge(&mut base, own),
            Some(v) => {
                // not a table: leave it for the typed parser to reject
                doc.insert(section.to_owned(), v);
                continue;
            }
            None => {}
        }
        doc.insert(section.to_owned(), toml::Value::Table(base));
    }
    let mut out = format!(
        "# [outer] and [inner]: parameter set {name:?} with this scenario's keys over it\n"
    );
    out.push_str(&toml::to_string(&doc).context("writing the resolved scenario")?);
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn scenario_keys_win_over_the_set_and_the_rest_of_the_set_stays() {
        let text = "[run]\nparams = \"tuned\"\n[outer]\ncontroller = \"pd\"\n[outer.pd]\nkp_per_s2 = [1.0, 2.0, 3.0]\n";
        let out: toml::Table = resolve(text, Path::new("s.toml")).unwrap().parse().unwrap();
        let set: toml::Table = TUNED.parse().unwrap();
        assert_eq!(out["outer"]["controller"].as_str(), Some("pd"));
        assert_eq!(
            out["outer"]["pd"]["kp_per_s2"],
            toml::Value::try_from([1.0, 2.0, 3.0]).unwrap()
        );
        assert_eq!(
            out["outer"]["pd"]["kd_per_s"],
            set["outer"]["pd"]["kd_per_s"]
        );
        assert_eq!(out["inner"]["lqr"], set["inner"]["lqr"]);
    }

    #[test]
    fn a_relative_key_file_is_anchored_at_the_scenario_and_an_absolute_one_kept() {
        let text = "[bridge]\nmode = \"offboard\"\n[bridge.signing]\nkey_file = \"keys/k\"\nlinks = [\"offboard\"]\n";
        let out: toml::Table = resolve(text, Path::new("/srv/bench/s.toml"))
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(
            out["bridge"]["signing"]["key_file"].as_str(),
            Some("/srv/bench/keys/k")
        );
        let abs = text.replace("keys/k", "/etc/k");
        assert_eq!(resolve(&abs, Path::new("/srv/s.toml")).unwrap(), abs);
    }

    #[test]
    fn a_bare_file_name_or_the_embedded_scenario_resolves_against_the_working_directory() {
        // no file to anchor: unchanged, whatever the origin
        for origin in ["s.toml", "<embedded configs/helix-calm.toml>"] {
            assert_eq!(
                resolve("[run]\nname = \"x\"\n", Path::new(origin)).unwrap(),
                "[run]\nname = \"x\"\n"
            );
        }
        // a relative file next to a bare file name: under the working directory
        let text = "[reference]\nkind = \"csv\"\nfile = \"t.csv\"\nyaw_rad = 0.0\n";
        let out: toml::Table = resolve(text, Path::new("s.toml")).unwrap().parse().unwrap();
        let want = std::env::current_dir().unwrap().join("t.csv");
        assert_eq!(
            out["reference"]["file"].as_str(),
            Some(want.display().to_string().as_str())
        );
    }

    #[test]
    fn unknown_sets_and_wrong_types_are_named() {
        let e = resolve("[run]\nparams = \"nope.toml\"\n", Path::new("dir/s.toml")).unwrap_err();
        assert!(format!("{e:#}").contains("run.params"), "{e:#}");
        let e = resolve("[run]\nparams = 3\n", Path::new("s.toml")).unwrap_err();
        assert!(format!("{e:#}").contains("run.params"), "{e:#}");
        // no key: unchanged
        assert_eq!(
            resolve("[run]\nname = \"x\"\n", Path::new("s.toml")).unwrap(),
            "[run]\nname = \"x\"\n"
        );
    }

    #[test]
    fn the_two_sets_differ_only_in_values_they_document() {
        let paper: toml::Table = PAPER.parse().unwrap();
        let tuned: toml::Table = TUNED.parse().unwrap();
        // the paper's weights are the paper's
        let lqr = &paper["inner"]["lqr"];
        assert_eq!(
            lqr["q_diag"],
            toml::Value::try_from([200.0, 200.0, 2.0, 2.0]).unwrap()
        );
        assert_eq!(
            lqr["r_diag"],
            toml::Value::try_from([1.0, 1.0, 1.0]).unwrap()
        );
        let mpc = &paper["outer"]["mpc"];
        assert_eq!(
            mpc["q_xy_diag"],
            toml::Value::try_from([40.0, 40.0, 1.0, 1.0]).unwrap()
        );
        assert_eq!(mpc["q_z_diag"], toml::Value::try_from([40.0, 1.0]).unwrap());
        let pso = &paper["outer"]["pso"];
        assert_eq!(pso["particles"].as_integer(), Some(10));
        assert_eq!(pso["iterations"].as_integer(), Some(8));
        assert_eq!(pso["lambda0"].as_float(), Some(0.7));
        assert!(
            paper["outer"].get("observer").is_none(),
            "the paper has no observer"
        );
        assert!(tuned["outer"].get("observer").is_some());
    }
}
