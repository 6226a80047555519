//! Config files with `--set key=value` overrides, laid over a config type's defaults.
//!
//! [`resolve`] turns a TOML text and a list of overrides into a value of any config type `C`
//! (serde, `Default`, `deny_unknown_fields`) in four steps:
//!
//! 1. parse the text into a TOML tree;
//! 2. apply each override: `key` is a dotted path (`env.action_bound`), `value` a TOML value
//!    (`0.5`, `[[0.3, 0.3], ...]`, `"em"`); a value that is not TOML is taken as a bare string, so
//!    `--set method=ump` works without quotes;
//! 3. check every key against the keys of `C::default()` serialised to TOML, so an unknown key is
//!    an [`Error::UnknownKey`] that names the full path and the closest valid key;
//! 4. lay the tree over the serialised defaults and deserialise. Every missing key thus takes the
//!    value of `C::default()`, also inside a table the file gives in part. When deserialising
//!    fails, each key the user gave is tried alone over the defaults to find the one at fault, and
//!    the error names it.
//!
//! A table with a `kind` key is an internally tagged enum (`member = { kind = "wind", ... }`):
//! when the user's `kind` differs from the default's, the user's table replaces the default one
//! whole instead of merging into it, and its keys are left to the variant's own
//! `deny_unknown_fields`.
//!
//! A [`Schema`] names the keys that the defaults leave out (optional values) and the tables
//! whose other keys belong to someone else (a domain's options, checked by the domain).
//!
//! **Presets.** A file may hold tables `[presets.NAME]` and choose one with `preset = "NAME"`
//! (or `--set preset=NAME`): the chosen table is laid over the rest of the file, and the other
//! overrides over both, so the order is defaults, file, preset, `--set`. The `preset` and
//! `presets` keys are read here and never reach the config type; an error about a value that the
//! preset gives names it as written, `presets.NAME.KEY` ([`locate`] does so for the config type's
//! own checks).
//!
//! Nothing here checks ranges; the config type's own `validate` does that afterwards.

use serde::de::DeserializeOwned;
use serde::Serialize;
use toml::{Table, Value};

use crate::error::one_line;
use crate::{Error, Result};

/// What the defaults of a config type do not show: see the [module docs](self).
#[derive(Debug, Clone, Copy, Default)]
pub struct Schema {
    /// Dotted keys that are valid although the defaults do not write them (`None` values).
    pub optional: &'static [&'static str],
    /// Dotted tables whose keys beyond the defaults' are not checked here.
    pub open: &'static [&'static str],
}

/// Reads a config of type `C` from TOML `text` with `overrides` (`key=value`) applied, as
/// described in the [module docs](self).
pub fn resolve<C>(text: &str, overrides: &[String]) -> Result<C>
where
    C: Serialize + DeserializeOwned + Default,
{
    resolve_with(text, overrides, &Schema::default())
}

/// [`resolve`] with a [`Schema`].
pub fn resolve_with<C>(text: &str, overrides: &[String], schema: &Schema) -> Result<C>
where
    C: Serialize + DeserializeOwned + Default,
{
    let mut user: Table = toml::from_str(text).map_err(|e| Error::Toml(e.to_string()))?;
    let preset = take_preset(&mut user, overrides)?;
    if let Some((_, table)) = &preset {
        merge(&mut user, table);
    }
    let file = user.clone();
    let written = |err: Error| written_as(err, preset.as_ref(), &file, overrides);
    for text in overrides {
        if !is_preset_override(text) {
            apply_override(&mut user, text)?;
        }
    }
    let defaults = Table::try_from(C::default()).expect("a config's defaults serialise to TOML");
    check_keys(&user, &defaults, "", &defaults, schema).map_err(written)?;
    let mut merged = defaults.clone();
    merge(&mut merged, &user);
    match merged.try_into::<C>() {
        Ok(config) => Ok(config),
        Err(err) => Err(written(
            attribute::<C>(&user, &defaults).unwrap_or_else(|| Error::Toml(message(&err))),
        )),
    }
}

/// `err` (of the config that `text` and `overrides` resolve to) with its key as the user wrote
/// it: a key that the chosen preset gives is `presets.NAME.KEY` in the file. For the errors of
/// a config type's own checks, which see the resolved config alone.
pub fn locate(err: Error, text: &str, overrides: &[String]) -> Error {
    let Ok(mut user) = toml::from_str::<Table>(text) else {
        return err;
    };
    match take_preset(&mut user, overrides) {
        Ok(preset) => {
            if let Some((_, table)) = &preset {
                merge(&mut user, table);
            }
            written_as(err, preset.as_ref(), &user, overrides)
        }
        Err(_) => err,
    }
}

/// `err` with its key moved under `presets.NAME.` when the chosen preset gives the key's value
/// in `file` (the file with the preset laid over it) and no override sets it (an override's
/// value wins over the preset's).
fn written_as(
    err: Error,
    preset: Option<&(String, Table)>,
    file: &Table,
    overrides: &[String],
) -> Error {
    let Some((name, table)) = preset else {
        return err;
    };
    // A table the preset gives may have keys from the rest of the file too: only a table that
    // the preset gives whole is its.
    let moved = |key: &str, whole: bool| {
        let plain = key.split('[').next().unwrap_or(key);
        let overridden = overrides.iter().any(|o| {
            o.split_once('=').is_some_and(|(k, _)| {
                let k = k.trim();
                k == plain || plain.starts_with(&format!("{k}."))
            })
        });
        let given = match get_path(table, plain) {
            // By text: NaN is not equal to itself.
            Some(t @ Value::Table(_)) => {
                whole || get_path(file, plain).map(Value::to_string) == Some(t.to_string())
            }
            Some(_) => true,
            None => false,
        };
        (!overridden && given).then(|| format!("presets.{name}.{key}"))
    };
    match err {
        Error::UnknownKey { key, closest } => Error::UnknownKey {
            key: moved(&key, true).unwrap_or(key),
            closest,
        },
        Error::InvalidConfig { key, reason } => Error::InvalidConfig {
            key: moved(&key, false).unwrap_or(key),
            reason,
        },
        other => other,
    }
}

/// Whether an override sets the preset (`preset=NAME`).
fn is_preset_override(text: &str) -> bool {
    text.split_once('=')
        .is_some_and(|(k, _)| k.trim() == "preset")
}

/// Takes the `preset` and `presets` keys out of `user`; returns the chosen preset's name and
/// table.
fn take_preset(user: &mut Table, overrides: &[String]) -> Result<Option<(String, Table)>> {
    let presets = match user.remove("presets") {
        None => Table::new(),
        Some(Value::Table(t)) => t,
        Some(_) => return Err(Error::config("presets", "must be a table of tables")),
    };
    let mut name = match user.remove("preset") {
        None => None,
        Some(Value::String(s)) => Some(s),
        Some(other) => {
            return Err(Error::config(
                "preset",
                format!("must be a preset's name, got {other}"),
            ))
        }
    };
    for text in overrides.iter().filter(|t| is_preset_override(t)) {
        let raw = text.split_once('=').expect("checked").1.trim();
        name = Some(raw.trim_matches('"').to_owned());
    }
    let Some(name) = name else { return Ok(None) };
    let names = presets.keys().cloned().collect::<Vec<_>>().join(", ");
    match presets.get(&name) {
        Some(Value::Table(preset)) => Ok(Some((name, preset.clone()))),
        Some(_) => Err(Error::config(format!("presets.{name}"), "must be a table")),
        None if names.is_empty() => Err(Error::config(
            "preset",
            format!("`{name}` names no preset: the file has no [presets.NAME] table"),
        )),
        None => Err(Error::config(
            "preset",
            format!("`{name}` is not one of the file's presets: {names}"),
        )),
    }
}

/// Serialises a config to TOML text, every key included (the resolved config of a run).
pub fn to_toml<C: Serialize>(config: &C) -> String {
    toml::to_string(config).expect("a config serialises to TOML")
}

/// Applies one `key=value` override to `tree`.
fn apply_override(tree: &mut Table, text: &str) -> Result<()> {
    let bad = |reason: String| Error::BadOverride {
        text: one_line(text),
        reason: one_line(&reason),
    };
    let Some((key, raw)) = text.split_once('=') else {
        return Err(bad("expected key=value".into()));
    };
    let key = key.trim();
    let path: Vec<&str> = key.split('.').collect();
    if path.iter().any(|p| {
        p.is_empty()
            || !p
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    }) {
        return Err(bad(format!(
            "`{key}` is not a dotted key like `env.action_bound`"
        )));
    }
    if raw.contains(['\n', '\r']) {
        return Err(bad(format!(
            "the value of `{key}` spans more than one line; give each key its own --set"
        )));
    }
    let value = parse_value(raw.trim()).map_err(bad)?;
    let (last, parents) = path.split_last().expect("split yields at least one part");
    let mut table = tree;
    for (depth, part) in parents.iter().enumerate() {
        let entry = table
            .entry((*part).to_owned())
            .or_insert_with(|| Value::Table(Table::new()));
        table = match entry {
            Value::Table(t) => t,
            _ => {
                return Err(bad(format!(
                    "`{}` is a value, not a table",
                    path[..=depth].join(".")
                )));
            }
        };
    }
    table.insert((*last).to_owned(), value);
    Ok(())
}

/// A TOML value from the right-hand side of an override; a bare word is a string.
fn parse_value(raw: &str) -> std::result::Result<Value, String> {
    match toml::from_str::<Table>(&format!("v = {raw}")) {
        Ok(mut t) => Ok(t.remove("v").expect("the key was just parsed")),
        Err(err) => {
            let bare = !raw.is_empty()
                && raw
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/'));
            if bare {
                Ok(Value::String(raw.to_owned()))
            } else {
                Err(format!("`{raw}` is not a TOML value ({})", message(&err)))
            }
        }
    }
}

/// Checks that every key of `user` exists in `defaults` (the serialised defaults) or is one
/// of `schema`'s, descending where both sides hold a table.
fn check_keys(
    user: &Table,
    defaults: &Table,
    prefix: &str,
    root: &Table,
    schema: &Schema,
) -> Result<()> {
    for (key, value) in user {
        let path = join(prefix, key);
        match defaults.get(key) {
            None if schema.optional.contains(&path.as_str()) || schema.open.contains(&prefix) => {}
            None => {
                return Err(Error::UnknownKey {
                    closest: closest_key(&path, root),
                    key: one_line(&path),
                })
            }
            Some(Value::Table(sub)) => {
                if let Value::Table(user_sub) = value {
                    if !other_kind(user_sub, sub) {
                        check_keys(user_sub, sub, &path, root, schema)?;
                    }
                }
            }
            Some(_) => {}
        }
    }
    Ok(())
}

/// Whether `user` is a tagged table of another `kind` than `schema`.
fn other_kind(user: &Table, schema: &Table) -> bool {
    matches!((user.get("kind"), schema.get("kind")), (Some(u), Some(s)) if u != s)
}

/// Lays `user` over `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut Table, user: &Table) {
    for (key, value) in user {
        match (base.get_mut(key), value) {
            (Some(Value::Table(b)), Value::Table(u)) if !other_kind(u, b) => merge(b, u),
            _ => {
                base.insert(key.clone(), value.clone());
            }
        }
    }
}

/// Finds the key the user gave whose value alone, over the defaults, fails to deserialise.
fn attribute<C: DeserializeOwned>(user: &Table, defaults: &Table) -> Option<Error> {
    let mut leaves = Vec::new();
    collect_leaves(user, "", &mut leaves);
    for (path, value) in leaves {
        let mut single = defaults.clone();
        set_path(&mut single, &path, value.clone());
        if let Err(err) = single.clone().try_into::<C>() {
            let reason = message(&err);
            if let Some(found) = within_kind::<C>(defaults, &single, &path, value, &reason) {
                return Some(found);
            }
            return Some(Error::config(
                &path,
                self::reason::<C>(defaults, &path, value, &reason),
            ));
        }
    }
    None
}

/// For a tagged table (`planner = { kind = "cem", ... }`) at `path` of `tree` that does not
/// deserialise, the key of it at fault: its kind, or the first key that fails with the kind
/// alone.
fn within_kind<C: DeserializeOwned>(
    defaults: &Table,
    tree: &Table,
    path: &str,
    value: &Value,
    reason: &str,
) -> Option<Error> {
    let Value::Table(table) = value else {
        return None;
    };
    // The kind itself, when it alone (every other key at its default) does not deserialise.
    let kind = table.get("kind")?;
    let mut alone = Table::new();
    alone.insert("kind".into(), kind.clone());
    let mut probe = tree.clone();
    set_path(&mut probe, path, Value::Table(alone.clone()));
    if probe.try_into::<C>().is_err() {
        let key = format!("{path}.kind");
        let reason = self::reason::<C>(defaults, &key, kind, reason);
        return Some(Error::config(key, reason));
    }
    table
        .iter()
        .filter(|(k, _)| *k != "kind")
        .find_map(|(key, v)| {
            let mut with = alone.clone();
            with.insert(key.clone(), v.clone());
            let mut single = tree.clone();
            set_path(&mut single, path, Value::Table(with));
            // Its own error: the table's may be about another of its keys.
            single.try_into::<C>().err().map(|e| {
                let key = format!("{path}.{key}");
                let reason = self::reason::<C>(defaults, &key, v, &message(&e));
                Error::config(key, reason)
            })
        })
}

/// Why `value` at `path` does not deserialise, naming the value and what the key allows.
fn reason<C: DeserializeOwned>(defaults: &Table, path: &str, value: &Value, err: &str) -> String {
    let given = value.to_string();
    // A name (an enum's variant) given as another type: serde's message ("invalid type: unit
    // variant", "wanted exactly 1 element") says neither what was given nor what is allowed.
    // A string that names no variant draws the list of names from the type itself.
    if !value.is_str() && matches!(get_path(defaults, path), Some(Value::String(_))) {
        let mut probe = defaults.clone();
        set_path(&mut probe, path, Value::String("\u{1}".into()));
        if let Err(e) = probe.try_into::<C>() {
            if let Some((_, allowed)) = message(&e).split_once("expected ") {
                return format!("{given} is not a name; expected {allowed}");
            }
        }
    }
    let named = err.contains(&given)
        || value
            .as_str()
            .is_some_and(|s| err.contains(&format!("`{s}`")));
    if named {
        err.to_owned()
    } else {
        format!("{given}: {err}")
    }
}

/// The value at a dotted path, if there is one.
fn get_path<'a>(tree: &'a Table, path: &str) -> Option<&'a Value> {
    let (parents, last) = match path.rsplit_once('.') {
        Some((p, l)) => (Some(p), l),
        None => (None, path),
    };
    let mut table = tree;
    for part in parents.into_iter().flat_map(|p| p.split('.')) {
        table = table.get(part)?.as_table()?;
    }
    table.get(last)
}

/// Every non-table value of `tree` with its dotted path, in key order.
fn collect_leaves<'a>(tree: &'a Table, prefix: &str, out: &mut Vec<(String, &'a Value)>) {
    for (key, value) in tree {
        let path = join(prefix, key);
        match value {
            Value::Table(sub) if !sub.is_empty() && !sub.contains_key("kind") => {
                collect_leaves(sub, &path, out)
            }
            _ => out.push((path, value)),
        }
    }
}

/// Sets the value at a dotted path, replacing whatever is on the way.
fn set_path(tree: &mut Table, path: &str, value: Value) {
    let parts: Vec<&str> = path.split('.').collect();
    let (last, parents) = parts.split_last().expect("a path has a part");
    let mut table = tree;
    for part in parents {
        let entry = table
            .entry((*part).to_owned())
            .or_insert_with(|| Value::Table(Table::new()));
        if !entry.is_table() {
            *entry = Value::Table(Table::new());
        }
        table = entry.as_table_mut().expect("made a table above");
    }
    table.insert((*last).to_owned(), value);
}

fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_owned()
    } else {
        format!("{prefix}.{key}")
    }
}

/// A TOML error as one line: its reason, without the source excerpt toml draws around a parse
/// error and without the trailing ``in `key` `` a deserialisation error adds (the caller names
/// the key itself).
fn message(err: &impl std::fmt::Display) -> String {
    let text = err.to_string();
    // Lines of the excerpt: `|`-led, `NN |`-led, and the "parse error at" heading.
    let excerpt = |l: &str| {
        l.starts_with('|')
            || l.starts_with("TOML parse error")
            || l.split_once('|').is_some_and(|(n, _)| {
                let n = n.trim();
                !n.is_empty() && n.chars().all(|c| c.is_ascii_digit())
            })
    };
    let key_suffix = |l: &str| l.starts_with("in `") && l.ends_with('`');
    let reasons: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !excerpt(l) && !key_suffix(l))
        .collect();
    if reasons.is_empty() {
        text
    } else {
        reasons.join("; ")
    }
}

/// The valid key nearest in spelling to the unknown `path`: by the edit distance between last
/// parts, plus one for a key under another table. `None` when nothing is within a third of the
/// key's length (at least 2).
fn closest_key(path: &str, root: &Table) -> Option<String> {
    let mut all = Vec::new();
    collect_paths(root, "", &mut all);
    let split = |p: &str| match p.rsplit_once('.') {
        Some((parent, last)) => (parent.to_owned(), last.to_owned()),
        None => (String::new(), p.to_owned()),
    };
    let (parent, last) = split(path);
    let limit = (last.chars().count() / 3).max(2);
    all.into_iter()
        .map(|c| {
            let (cp, cl) = split(&c);
            (levenshtein(&last, &cl) + usize::from(cp != parent), c)
        })
        .filter(|(d, _)| *d <= limit)
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c)
}

/// Every key path of `tree`, tables included.
fn collect_paths(tree: &Table, prefix: &str, out: &mut Vec<String>) {
    for (key, value) in tree {
        let path = join(prefix, key);
        out.push(path.clone());
        if let Value::Table(sub) = value {
            collect_paths(sub, &path, out);
        }
    }
}

/// Edit distance (insertions, deletions, substitutions) between two strings.
fn levenshtein(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let above = row[j + 1];
            row[j + 1] = (above + 1)
                .min(row[j] + 1)
                .min(diagonal + usize::from(ca != cb));
            diagonal = above;
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    use super::*;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Inner {
        rate: f64,
        pairs: Vec<[f64; 2]>,
    }

    impl Default for Inner {
        fn default() -> Self {
            Inner {
                rate: 0.5,
                pairs: vec![[1.0, 2.0]],
            }
        }
    }

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Outer {
        name: String,
        steps: usize,
        inner: Inner,
    }

    impl Default for Outer {
        fn default() -> Self {
            Outer {
                name: "midl".into(),
                steps: 10,
                inner: Inner::default(),
            }
        }
    }

    fn sets(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn missing_keys_take_the_defaults_also_inside_a_partial_table() {
        let c: Outer = resolve("[inner]\nrate = 2.0\n", &[]).unwrap();
        assert_eq!(
            c,
            Outer {
                inner: Inner {
                    rate: 2.0,
                    ..Inner::default()
                },
                ..Outer::default()
            }
        );
    }

    #[test]
    fn overrides_parse_toml_values_and_bare_words() {
        let c: Outer = resolve(
            "steps = 3",
            &sets(&[
                "inner.pairs=[[0.3, 0.3], [-1, 2.5]]",
                "name=ump",
                "steps = 7",
            ]),
        )
        .unwrap();
        assert_eq!(c.steps, 7);
        assert_eq!(c.name, "ump");
        assert_eq!(c.inner.pairs, vec![[0.3, 0.3], [-1.0, 2.5]]);
    }

    #[test]
    fn unknown_keys_name_the_path_and_the_closest_key() {
        let err = resolve::<Outer>("[inner]\nrat = 1.0\n", &[]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown config key `inner.rat`; the closest valid key is `inner.rate`"
        );
        let err = resolve::<Outer>("", &sets(&["rate=1"])).unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown config key `rate`; the closest valid key is `inner.rate`"
        );
        let err = resolve::<Outer>("zzzzzzzz = 1", &[]).unwrap_err();
        assert_eq!(err.to_string(), "unknown config key `zzzzzzzz`");
    }

    #[test]
    fn type_errors_name_the_key() {
        let err = resolve::<Outer>("[inner]\nrate = \"fast\"\n", &[]).unwrap_err();
        assert_eq!(err.key(), Some("inner.rate"), "{err}");
        let err = resolve::<Outer>("", &sets(&["steps=-1"])).unwrap_err();
        assert_eq!(err.key(), Some("steps"), "{err}");
        let err = resolve::<Outer>("", &sets(&["inner.pairs=[[1, 2, 3]]"])).unwrap_err();
        assert_eq!(err.key(), Some("inner.pairs"), "{err}");
    }

    #[test]
    fn malformed_overrides_are_refused() {
        for bad in [
            "steps",
            "inner..rate=1",
            "inner.rate=[1,",
            "name.x=1",
            "steps=1\nname=\"x\"",
        ] {
            let err = resolve::<Outer>("", &sets(&[bad])).unwrap_err();
            assert!(
                matches!(err, Error::BadOverride { .. } | Error::InvalidConfig { .. }),
                "{bad}: {err}"
            );
        }
        assert!(matches!(
            resolve::<Outer>("steps = ", &[]),
            Err(Error::Toml(_))
        ));
    }

    #[test]
    fn levenshtein_counts_edits() {
        assert_eq!(levenshtein("kitten", "sitting"), 3);
        assert_eq!(levenshtein("", "abc"), 3);
        assert_eq!(levenshtein("same", "same"), 0);
    }
}
