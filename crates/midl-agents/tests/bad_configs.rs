//! Any config, however wrong, is refused without a panic by an error that names the key at
//! fault; a value of the wrong type or variant is named with what the key allows.
//!
//! The cases are random edits of the shipped config files and of an empty one: real keys of
//! [`RunConfig`] (found by serialising resolved configs, so a new key is covered without
//! listing it here), misspelt keys and unknown tables under real ones, each given a value of
//! any type (integers and floats of any size and sign, NaN and infinities, empty strings and
//! strings with newlines, arrays, tables, the names of real variants), written into the TOML
//! document or given as a `--set key=value` override, and checked as `midl pretrain` and
//! `midl finetune` check a config before they write anything ([`RunConfig::load`], then
//! [`RunConfig::preflight`]).

use std::collections::BTreeSet;
use std::panic::{catch_unwind, AssertUnwindSafe};

use midl_agents::{Error, Phase, RunConfig};
use proptest::prelude::*;
use proptest::test_runner::{RngAlgorithm, TestCaseError, TestRng, TestRunner};
use toml::{Table, Value};

/// The documents the edits start from: no file, and the shipped configs; URLB's on the
/// cart-pole, since its MuJoCo domains need a feature these tests are built without.
fn bases() -> &'static [String] {
    static BASES: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    BASES.get_or_init(|| {
        let urlb = include_str!("../../../configs/urlb.toml");
        let on_cartpole = urlb.replace(
            "domain = \"walker\"\ntask = \"stand\"",
            "domain = \"cartpole\"\ntask = \"swingup\"",
        );
        assert_ne!(
            on_cartpole, urlb,
            "urlb.toml names its domain and task as expected"
        );
        vec![
            String::new(),
            include_str!("../../../configs/toy.toml").to_owned(),
            include_str!("../../../configs/native.toml").to_owned(),
            on_cartpole,
        ]
    })
}

/// Names the config's string keys take (methods, backbones, matchings, planners, domains,
/// tasks, member kinds, activations), so that the edits also reach the checks behind a valid
/// variant.
const WORDS: &[&str] = &[
    "midl",
    "ump",
    "ump-moe",
    "euclid",
    "diayn",
    "aps",
    "oracle",
    "icm",
    "rnd",
    "state",
    "told",
    "none",
    "skill",
    "em",
    "ot",
    "shared",
    "mppi",
    "cem",
    "wind",
    "mlp",
    "cartpole",
    "point_mass_wind",
    "pendulum",
    "reacher",
    "swingup",
    "balance",
    "reward_free",
    "elu",
    "relu",
];

/// Keys the resolved configs leave out, and the preset keys read before the config type.
const EXTRA_KEYS: &[&str] = &[
    "matching",
    "env.task",
    "env.action_repeat",
    "env.episode_length",
    "finetune.lr",
    "preset",
    "presets.small.seed",
    "planner.kind",
];

/// One edit of a config: a dotted key and a value, written into the document or given as an
/// override; or an override's raw text.
#[derive(Debug, Clone)]
enum Edit {
    Document(String, Value),
    Override(String, Value),
    Raw(String),
}

impl Edit {
    /// The dotted key the edit is about (the raw text's part before `=`).
    fn key(&self) -> &str {
        match self {
            Edit::Document(k, _) | Edit::Override(k, _) => k,
            Edit::Raw(text) => text
                .split_once('=')
                .map_or(text.as_str(), |(k, _)| k)
                .trim(),
        }
    }

    fn value(&self) -> Option<&Value> {
        match self {
            Edit::Document(_, v) | Edit::Override(_, v) => Some(v),
            Edit::Raw(_) => None,
        }
    }
}

/// One case: a base document and the edits laid over it.
#[derive(Debug, Clone)]
struct Case {
    base: usize,
    edits: Vec<Edit>,
}

impl Case {
    /// The document's text and the overrides, as the command line would pass them.
    fn inputs(&self) -> (String, Vec<String>) {
        let mut doc: Table = toml::from_str(&bases()[self.base]).expect("a shipped config parses");
        let mut sets = Vec::new();
        for edit in &self.edits {
            match edit {
                Edit::Document(key, value) => set_path(&mut doc, key, value.clone()),
                Edit::Override(key, value) => sets.push(format!("{key}={value}")),
                Edit::Raw(text) => sets.push(text.clone()),
            }
        }
        let text = toml::to_string(&doc).expect("an edited document serialises");
        (text, sets)
    }
}

/// Sets the value at a dotted path of `tree`, making tables on the way (and replacing a value
/// that is in the way by one).
fn set_path(tree: &mut Table, path: &str, value: Value) {
    let mut parts = path.split('.').collect::<Vec<_>>();
    let last = parts.pop().expect("a path has a part");
    let mut table = tree;
    for part in parts {
        let entry = table
            .entry(part.to_owned())
            .or_insert_with(|| Value::Table(Table::new()));
        if !entry.is_table() {
            *entry = Value::Table(Table::new());
        }
        table = entry.as_table_mut().expect("made a table above");
    }
    table.insert(last.to_owned(), value);
}

/// Every leaf of `tree` with its dotted path, and every table's path.
fn paths(tree: &Table, prefix: &str, leaves: &mut Vec<(String, Value)>, tables: &mut Vec<String>) {
    for (key, value) in tree {
        let path = if prefix.is_empty() {
            key.clone()
        } else {
            format!("{prefix}.{key}")
        };
        match value {
            Value::Table(sub) => {
                tables.push(path.clone());
                paths(sub, &path, leaves, tables);
            }
            other => leaves.push((path, other.clone())),
        }
    }
}

/// The real keys: every leaf of the resolved configs of the bases (and of variants the
/// defaults do not show), with a default value of each, and the tables.
fn real_keys() -> (Vec<(String, Value)>, Vec<String>) {
    let mut leaves = Vec::new();
    let mut tables = Vec::new();
    let variants = [
        vec![],
        vec!["planner.kind=cem".to_string()],
        vec!["backbone=state".to_string()],
        vec![
            "backbone=state".to_string(),
            "ensemble.member.kind=mlp".to_string(),
        ],
    ];
    for base in bases() {
        for sets in &variants {
            let Ok(config) = RunConfig::load(base, sets) else {
                continue;
            };
            let tree: Table = toml::from_str(&config.to_toml()).expect("a resolved config parses");
            paths(&tree, "", &mut leaves, &mut tables);
        }
    }
    let mut seen = BTreeSet::new();
    leaves.retain(|(k, _)| seen.insert(k.clone()));
    let mut seen = BTreeSet::new();
    tables.retain(|k| seen.insert(k.clone()));
    for key in EXTRA_KEYS {
        if !leaves.iter().any(|(k, _)| k == key) {
            leaves.push(((*key).to_owned(), Value::String(String::new())));
        }
    }
    (leaves, tables)
}

fn ident() -> impl Strategy<Value = String> {
    "[a-z][a-z_]{0,11}"
}

/// A misspelling of `key`: its last part with one character dropped, doubled, swapped or
/// replaced.
fn misspelt(key: String) -> impl Strategy<Value = String> {
    (0usize..4, any::<prop::sample::Index>(), "[a-z_]").prop_map(move |(how, at, c)| {
        let (parent, last) = match key.rsplit_once('.') {
            Some((p, l)) => (format!("{p}."), l.to_owned()),
            None => (String::new(), key.clone()),
        };
        let mut chars: Vec<char> = last.chars().collect();
        let i = at.index(chars.len());
        let c = c.chars().next().expect("one character");
        match how {
            0 if chars.len() > 1 => {
                chars.remove(i);
            }
            1 => chars.insert(i, chars[i]),
            2 if i + 1 < chars.len() => chars.swap(i, i + 1),
            _ => chars[i] = c,
        }
        format!("{parent}{}", chars.into_iter().collect::<String>())
    })
}

fn key_strategy(leaves: &[(String, Value)], tables: &[String]) -> BoxedStrategy<String> {
    let leaf_keys: Vec<String> = leaves.iter().map(|(k, _)| k.clone()).collect();
    let leaf = prop::sample::select(leaf_keys.clone());
    let table = prop::sample::select(tables.to_vec());
    prop_oneof![
        8 => leaf.clone(),
        1 => table.clone(),
        3 => prop::sample::select(leaf_keys.clone()).prop_flat_map(misspelt),
        2 => (table, ident(), prop::option::of(ident()))
            .prop_map(|(t, a, b)| match b {
                Some(b) => format!("{t}.{a}.{b}"),
                None => format!("{t}.{a}"),
            }),
        1 => prop::collection::vec(ident(), 1..4).prop_map(|p| p.join(".")),
        2 => (prop::sample::select(&["small", "paper"][..]), prop::sample::select(leaf_keys))
            .prop_map(|(preset, key)| format!("presets.{preset}.{key}")),
    ]
    .boxed()
}

fn scalar() -> BoxedStrategy<Value> {
    let int = prop_oneof![
        any::<i64>(),
        -3i64..=3,
        0i64..100_000,
        Just(i64::MAX),
        Just(i64::MIN),
        Just(1i64 << 40),
    ];
    let float = prop_oneof![
        any::<f64>(),
        -2.0f64..2.0,
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(1e300),
        Just(-1e-300),
        Just(0.0),
    ];
    let string = prop_oneof![
        Just(String::new()),
        Just("\n".to_owned()),
        Just("a\nb".to_owned()),
        prop::sample::select(WORDS).prop_map(str::to_owned),
        ident(),
        any::<String>(),
    ];
    prop_oneof![
        3 => int.prop_map(Value::Integer),
        3 => float.prop_map(Value::Float),
        3 => string.prop_map(Value::String),
        1 => any::<bool>().prop_map(Value::Boolean),
        1 => Just(Value::Datetime("1979-05-27T07:32:00Z".parse().expect("a TOML date"))),
    ]
    .boxed()
}

fn value_strategy() -> BoxedStrategy<Value> {
    let scalar = scalar();
    let floats = prop_oneof![-2.0f64..2.0, Just(f64::NAN), Just(1e300)].prop_map(Value::Float);
    prop_oneof![
        10 => scalar.clone(),
        2 => prop::collection::vec(scalar.clone(), 0..4).prop_map(Value::Array),
        2 => prop::collection::vec(
            prop::collection::vec(floats, 0..4).prop_map(Value::Array),
            0..6,
        )
        .prop_map(Value::Array),
        1 => prop::collection::btree_map(ident(), scalar.clone(), 0..3)
            .prop_map(|m| Value::Table(m.into_iter().collect())),
        1 => (prop::sample::select(WORDS), ident(), scalar)
            .prop_map(|(kind, k, v)| {
                let mut t = Table::new();
                t.insert("kind".into(), Value::String(kind.into()));
                t.insert(k, v);
                Value::Table(t)
            }),
    ]
    .boxed()
}

/// A value of the type of `default`: small and large, valid and not, so that edits also get
/// past the types to the ranges and the checks of a run.
fn like(default: &Value) -> BoxedStrategy<Value> {
    match default {
        Value::Integer(d) => {
            let d = *d;
            prop_oneof![
                0i64..=4,
                Just(d),
                (0i64..=8).prop_map(move |k| d.saturating_mul(k)),
                Just(1i64 << 24),
                Just(1i64 << 40),
                Just(-1i64),
            ]
            .prop_map(Value::Integer)
            .boxed()
        }
        Value::Float(d) => {
            let d = *d;
            prop_oneof![
                -1.0f64..2.0,
                (0.0f64..4.0).prop_map(move |k| d * k),
                Just(f64::NAN),
                Just(f64::INFINITY),
                Just(-d),
                Just(0.0),
            ]
            .prop_map(Value::Float)
            .boxed()
        }
        Value::String(_) => {
            prop_oneof![prop::sample::select(WORDS).prop_map(str::to_owned), ident()]
                .prop_map(Value::String)
                .boxed()
        }
        Value::Boolean(_) => any::<bool>().prop_map(Value::Boolean).boxed(),
        Value::Array(items) => match items.first() {
            Some(first) => prop::collection::vec(like(first), 0..5)
                .prop_map(Value::Array)
                .boxed(),
            None => Just(Value::Array(Vec::new())).boxed(),
        },
        other => Just(other.clone()).boxed(),
    }
}

fn edit_strategy(leaves: &[(String, Value)], tables: &[String]) -> BoxedStrategy<Edit> {
    let keyed = (key_strategy(leaves, tables), value_strategy());
    let typed = prop::sample::select(leaves.to_vec())
        .prop_flat_map(|(key, default)| (Just(key), like(&default), any::<bool>()))
        .prop_map(|(key, value, document)| {
            if document {
                Edit::Document(key, value)
            } else {
                Edit::Override(key, value)
            }
        });
    prop_oneof![
        4 => typed,
        2 => keyed.clone().prop_map(|(k, v)| Edit::Document(k, v)),
        2 => keyed.prop_map(|(k, v)| Edit::Override(k, v)),
        1 => "[a-z._ =\\[\\]\"'0-9-]{0,24}".prop_map(Edit::Raw),
    ]
    .boxed()
}

fn case_strategy() -> BoxedStrategy<Case> {
    let (leaves, tables) = real_keys();
    (
        0..bases().len(),
        prop::collection::vec(edit_strategy(&leaves, &tables), 1..4),
    )
        .prop_map(|(base, edits)| Case { base, edits })
        .boxed()
}

/// Whether dotted key `a` is `b` or a table above it (an array index of `a` aside).
fn above(a: &str, b: &str) -> bool {
    let a = a.split('[').next().unwrap_or(a);
    a == b || b.strip_prefix(a).is_some_and(|rest| rest.starts_with('.'))
}

/// Whether the message `text` about `key` names the edited key `edit` by its last part, as a
/// key of the same table (`init_low[0]` of `env.init_high[0]`).
fn names_sibling(key: &str, edit: &str, text: &str) -> bool {
    // A preset's keys are the table's keys too.
    let resolved = |k: &str| {
        k.strip_prefix("presets.")
            .and_then(|rest| rest.split_once('.'))
            .map_or(k.to_owned(), |(_, inner)| inner.to_owned())
    };
    let parent = |k: &str| resolved(k).rsplit_once('.').map(|(p, _)| p.to_owned());
    let last = edit.rsplit('.').next().unwrap_or(edit);
    parent(key).is_some() && parent(key) == parent(edit) && text.contains(&format!("`{last}"))
}

/// `text` as an error quotes it, on one line.
fn one_line(text: &str) -> String {
    text.replace('\r', "\\r").replace('\n', "\\n")
}

/// Where a refusal came from: reading the config, or the checks of a run before it builds.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Stage {
    Load,
    Preflight,
}

/// The keys an edit may be named by: its own, and where the edit is in a preset's table, the
/// key the preset sets (the checks of a run see the resolved config, not the file).
fn names(edit: &Edit, stage: Stage) -> Vec<String> {
    let key = edit.key().to_owned();
    let mut out = vec![key.clone()];
    if stage == Stage::Preflight {
        if let Some(rest) = key.strip_prefix("presets.") {
            if let Some((_, inner)) = rest.split_once('.') {
                out.push(inner.to_owned());
            }
        }
    }
    out
}

/// What a refusal must say of `case`'s edits: the key at fault and, for a value of the wrong
/// type or variant, the value and what is allowed.
fn check_error(case: &Case, err: &Error, sets: &[String], stage: Stage) -> Result<(), String> {
    let text = midl_agents::error_chain(err);
    if text.lines().count() != 1 {
        return Err(format!("the error is more than one line: {text}"));
    }
    let edits = || case.edits.iter().flat_map(|e| names(e, stage));
    match err {
        Error::UnknownKey { key, .. } => {
            // The edited key, a table above it, a key inside an edited table's value, or the
            // key of a table whose `kind` an edit changed (the keys of the old kind).
            let related = edits().any(|e| {
                above(key, &e)
                    || above(&e, key)
                    || e.strip_suffix(".kind")
                        .is_some_and(|table| key.starts_with(&format!("{table}.")))
            });
            if !related {
                return Err(format!(
                    "unknown key `{key}` is none of the edited keys: {text}"
                ));
            }
        }
        Error::InvalidConfig { key, .. } => {
            // The key named is the edited one, a table above it, a key inside an edited table,
            // or another key whose check reads the edited one (`backbone` for `method`), when
            // the message names the edited key or its value.
            let related = edits().any(|e| {
                above(key, &e)
                    || above(&e, key)
                    || text.contains(&format!("`{e}`"))
                    || names_sibling(key, &e, &text)
            }) || case.edits.iter().any(|e| {
                e.value().is_some_and(|v| match v {
                    Value::String(s) if !s.is_empty() => {
                        text.contains(&format!("`{}`", one_line(s)))
                    }
                    _ => false,
                })
            });
            if !related {
                return Err(format!("`{key}` is none of the edited keys: {text}"));
            }
            // The value, where one edit alone gives the key.
            let mut at_key = case.edits.iter().filter(|e| {
                names(e, stage)
                    .iter()
                    .any(|n| above(key, n) || above(n, key))
            });
            if let (Some(edit), None) = (at_key.next(), at_key.next()) {
                let own = names(edit, stage).iter().any(|n| above(key, n));
                if let (true, Some(v)) = (own, edit.value()) {
                    check_value_named(v, &text)?;
                    let allowed = ["expected", "one of", " are "];
                    if names(edit, stage).iter().any(|n| is_wrong_type(n, v))
                        && !allowed.iter().any(|a| text.contains(a))
                    {
                        return Err(format!(
                            "a {} at `{key}` is refused without what the key allows: {text}",
                            v.type_str()
                        ));
                    }
                }
            }
        }
        Error::BadOverride { text: given, .. } => {
            if !sets.iter().any(|s| one_line(s) == *given) {
                return Err(format!("the override named is none given: {text}"));
            }
        }
        other => {
            if !edits().any(|e| text.contains(&format!("`{e}`"))) {
                return Err(format!(
                    "an error that names no edited key: {other:?}: {text}"
                ));
            }
        }
    }
    Ok(())
}

/// A refusal of `value` at its key names it (scalars as written, arrays and tables by kind)
/// and says what the key allows.
fn check_value_named(value: &Value, text: &str) -> Result<(), String> {
    let has = |s: String| text.contains(&one_line(&s));
    let named = match value {
        Value::String(s) => has(s.clone()) || has(format!("{s:?}")) || has(value.to_string()),
        // An integer where a float is wanted is that float; the planners' settings are f32.
        Value::Integer(i) => {
            let f = *i as f64;
            has(i.to_string())
                || has(f.to_string())
                || has(format!("{f:?}"))
                || has(format!("{:?}", f as f32))
        }
        Value::Float(f) => {
            has(f.to_string())
                || has(format!("{f:?}"))
                || has(value.to_string())
                || has(format!("{:?}", *f as f32))
        }
        Value::Boolean(b) => has(b.to_string()),
        Value::Datetime(d) => has(d.to_string()),
        // An array by its kind, or by the item at fault.
        Value::Array(items) => {
            has("sequence".into())
                || has(value.to_string())
                || text.contains('[')
                || items.iter().any(|v| check_value_named(v, text).is_ok())
        }
        Value::Table(_) => has("map".into()) || text.contains('{'),
    };
    if !named {
        return Err(format!("the error does not name the value {value}: {text}"));
    }
    Ok(())
}

/// Whether `value` is of another type than the default at the real key `key` (an integer
/// where a float is wanted is none).
fn is_wrong_type(key: &str, value: &Value) -> bool {
    static KEYS: std::sync::OnceLock<Vec<(String, Value)>> = std::sync::OnceLock::new();
    let leaves = &KEYS.get_or_init(|| real_keys().0);
    let Some((_, default)) = leaves.iter().find(|(k, _)| k == key) else {
        return false;
    };
    if EXTRA_KEYS.contains(&key) {
        return false;
    }
    match (default, value) {
        (Value::Float(_), Value::Integer(_)) | (Value::Array(_), Value::Array(_)) => false,
        (d, v) => d.type_str() != v.type_str(),
    }
}

/// How a case ended, for counting that the cases reach every check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Ending {
    Accepted,
    UnknownKey,
    BadOverride,
    /// A value refused while reading the config.
    BadValue,
    /// A value, the environment or a size refused by the checks of a run.
    RefusedByRun,
}

/// Loads and checks `case` as `midl pretrain` and `midl finetune` do; an error describes what
/// the refusal (or a panic) got wrong.
fn check(case: &Case) -> Result<Ending, String> {
    let (text, sets) = case.inputs();
    let outcome = catch_unwind(AssertUnwindSafe(|| {
        let config = RunConfig::load(&text, &sets).map_err(|e| (Stage::Load, e))?;
        config
            .preflight(Phase::Pretrain)
            .and_then(|_| config.preflight(Phase::Finetune))
            .map(|_| ())
            .map_err(|e| (Stage::Preflight, e))
    }));
    let result = outcome.map_err(|panic| {
        let what = panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
            .unwrap_or_default();
        format!("panicked: {what}")
    })?;
    match result {
        Ok(()) => Ok(Ending::Accepted),
        Err((stage, err)) => check_error(case, &err, &sets, stage).map(|()| match (stage, &err) {
            (Stage::Preflight, _) => Ending::RefusedByRun,
            (_, Error::UnknownKey { .. }) => Ending::UnknownKey,
            (_, Error::BadOverride { .. }) => Ending::BadOverride,
            _ => Ending::BadValue,
        }),
    }
    .map_err(|e| format!("{e}\n--- document:\n{text}--- overrides: {sets:?}"))
}

/// The runner: a fixed seed, so that the same cases run everywhere; at least `cases` of them
/// (`PROPTEST_CASES` asks for more).
fn runner(cases: u32) -> TestRunner {
    let defaults = ProptestConfig::default();
    let config = ProptestConfig {
        cases: cases.max(defaults.cases),
        failure_persistence: None,
        // A failing case shrinks in seconds; the default's bound takes minutes here.
        max_shrink_iters: 4096,
        ..defaults
    };
    TestRunner::new_with_rng(config, TestRng::deterministic_rng(RngAlgorithm::ChaCha))
}

#[test]
fn every_refused_config_names_the_key_at_fault_and_nothing_panics() {
    let mut runner = runner(10_000);
    let cases = runner.config().cases;
    let endings = std::cell::RefCell::new(std::collections::BTreeMap::<Ending, u32>::new());
    runner
        .run(&case_strategy(), |case| {
            let ending = check(&case).map_err(TestCaseError::fail)?;
            *endings.borrow_mut().entry(ending).or_default() += 1;
            Ok(())
        })
        .unwrap();
    // The cases reach every check, and some configs pass them all: a generator that made only
    // unparsable or only valid configs would check nothing.
    let endings = endings.into_inner();
    eprintln!("endings of {cases} cases: {endings:?}");
    for ending in [
        Ending::Accepted,
        Ending::UnknownKey,
        Ending::BadOverride,
        Ending::BadValue,
        Ending::RefusedByRun,
    ] {
        let n = endings.get(&ending).copied().unwrap_or(0);
        assert!(
            n >= cases / 100,
            "only {n} of {cases} cases ended {ending:?}: {endings:?}"
        );
    }
}
