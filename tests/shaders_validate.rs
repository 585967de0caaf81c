//! Every WGSL file under `shaders/` is parsed and validated by naga, with
//! its `#import`s expanded, on the CPU: no GPU needed.

use std::path::{Path, PathBuf};

use srtf::gpu::shaders;

fn shader_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders")
}

/// Paths of every `.wgsl` file under `dir`, relative to it, with `/` separators.
fn wgsl_files(dir: &Path, prefix: &str, out: &mut Vec<String>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for path in entries {
        let name = path.file_name().unwrap().to_str().unwrap().to_owned();
        if path.is_dir() {
            wgsl_files(&path, &format!("{prefix}{name}/"), out);
        } else if name.ends_with(".wgsl") {
            out.push(format!("{prefix}{name}"));
        }
    }
}

/// naga's verdict on one composed source: `Err` with its diagnostics.
fn validate(name: &str, source: &str) -> Result<(), String> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| e.emit_to_string_with_path(source, name))?;
    let mut validator =
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all());
    validator.validate(&module).map_err(|e| e.emit_to_string_with_path(source, name))?;
    Ok(())
}

#[test]
fn every_wgsl_file_is_valid() {
    let dir = shader_dir();
    let mut files = Vec::new();
    wgsl_files(&dir, "", &mut files);
    assert!(!files.is_empty(), "no .wgsl files found under {}", dir.display());
    let from_disk = |name: &str| std::fs::read_to_string(dir.join(name)).ok();
    let mut failures = Vec::new();
    for name in &files {
        if shaders::raw(name).is_err() {
            failures.push(format!("{name}: not listed in srtf::gpu::shaders::FILES"));
        }
        match shaders::compose_with(name, &from_disk) {
            Ok(source) => {
                if let Err(e) = validate(name, &source) {
                    failures.push(format!("{name}: invalid (line numbers are in the composed source):\n{e}"));
                }
            }
            Err(e) => failures.push(format!("{name}: {e}")),
        }
    }
    for (name, _) in shaders::FILES {
        if !files.iter().any(|f| f == name) {
            failures.push(format!("{name}: listed in FILES but not under shaders/"));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} shader files failed:\n\n{}",
        failures.len(),
        files.len(),
        failures.join("\n\n")
    );
    println!("validated {} shader files: {}", files.len(), files.join(", "));
}

#[test]
fn an_invalid_shader_is_reported() {
    // The check above must be able to fail: a type error and a parse error.
    let err = validate("bad.wgsl", "fn f() -> f32 { return vec2<f32>(1.0); }").unwrap_err();
    assert!(err.contains("bad.wgsl"), "{err}");
    assert!(validate("bad.wgsl", "fn f( {").is_err());
    assert!(validate("good.wgsl", "fn f() -> f32 { return 1.0; }").is_ok());
}

/// `source` without its comments.
fn strip_comments(source: &str) -> String {
    let mut out = String::with_capacity(source.len());
    let mut rest = source;
    while let Some(i) = rest.find('/') {
        out.push_str(&rest[..i]);
        let tail = &rest[i..];
        if tail.starts_with("//") {
            // A line comment ends where naga's lexer ends one.
            let end = ['\n', '\r', '\u{0B}', '\u{0C}', '\u{85}', '\u{2028}', '\u{2029}'];
            rest = tail.find(end).map_or("", |j| &tail[j..]);
        } else if tail.starts_with("/*") {
            rest = tail.find("*/").map_or("", |j| &tail[j + 2..]);
        } else {
            out.push('/');
            rest = &tail[1..];
        }
    }
    out.push_str(rest);
    out
}

fn is_ident_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_'
}

/// Byte offsets of `word` as a whole identifier in `s`.
fn word_at(s: &str, word: &str) -> Vec<usize> {
    s.match_indices(word)
        .map(|(i, _)| i)
        .filter(|&i| {
            let before = s[..i].chars().next_back().is_none_or(|c| !is_ident_char(c));
            let after = s[i + word.len()..].chars().next().is_none_or(|c| !is_ident_char(c));
            before && after
        })
        .collect()
}

/// The text between the bracket that opens at `open` and its match.
fn bracketed(s: &str, open: usize, l: char, r: char) -> Option<&str> {
    let mut depth = 0;
    for (i, c) in s[open..].char_indices() {
        if c == l {
            depth += 1;
        } else if c == r {
            depth -= 1;
            if depth == 0 {
                return Some(&s[open + 1..open + i]);
            }
        }
    }
    None
}

/// What makes a loop of `source` other than counted: each `for` must be
/// `for (var i = START; i < BOUND; i++)` (`<` only: with `<=` a bound of
/// the type's largest value never ends), BOUND made of literals, operators
/// and identifiers declared `const` or `override` and never as a `var` or
/// `let`, and its body must not assign `i` or take its address (through
/// parentheses too); `loop` and `while` are refused. So the counter rises
/// by one an iteration, nothing else writes it, and the test turns false
/// within 2^32 iterations. (What `srtf::gpu::shaders::COUNTED_LOOPS`
/// promises.) A text check, erring on the side of refusing.
fn uncounted_loops(source: &str) -> Vec<String> {
    let s = strip_comments(source);
    let mut problems = Vec::new();
    for word in ["loop", "while"] {
        if !word_at(&s, word).is_empty() {
            problems.push(format!("a `{word}` statement"));
        }
    }
    // The keyword before an occurrence of `name` (`const N`, `var N`,
    // `var<private> N`), if any.
    let keyword_before = |i: usize| {
        let before = s[..i].trim_end();
        let before = match before.strip_suffix('>') {
            Some(b) => b.rfind('<').map_or(before, |j| b[..j].trim_end()),
            None => before,
        };
        let start = before.rfind(|c: char| !is_ident_char(c)).map_or(0, |j| j + 1);
        &before[start..]
    };
    let declared = |name: &str| {
        let kws: Vec<&str> = word_at(&s, name).into_iter().map(keyword_before).collect();
        kws.iter().any(|k| ["const", "override"].contains(k)) && !kws.iter().any(|k| ["var", "let"].contains(k))
    };
    for at in word_at(&s, "for") {
        let Some(open) = s[at..].find('(').map(|j| at + j) else {
            problems.push("a `for` without a header".into());
            continue;
        };
        let header = bracketed(&s, open, '(', ')').unwrap_or("");
        let parts: Vec<&str> = header.split(';').map(str::trim).collect();
        let describe = format!("`for ({header})`");
        if parts.len() != 3 {
            problems.push(format!("{describe}: not init; condition; step"));
            continue;
        }
        let Some(name) = parts[0]
            .strip_prefix("var ")
            .and_then(|r| r.split(['=', ':']).next())
            .map(str::trim)
            .filter(|n| !n.is_empty() && n.chars().all(is_ident_char))
        else {
            problems.push(format!("{describe}: the counter is not a new `var`"));
            continue;
        };
        let bound = parts[1]
            .strip_prefix(name)
            .map(str::trim_start)
            .and_then(|r| r.strip_prefix('<'))
            .filter(|r| !r.starts_with('=') && !r.starts_with('<'));
        match bound {
            None => problems.push(format!("{describe}: the condition is not `{name} < BOUND`")),
            Some(bound) => {
                let mut ident = String::new();
                for c in bound.chars().chain(std::iter::once(' ')) {
                    if is_ident_char(c) {
                        ident.push(c);
                        continue;
                    }
                    let literal = ident.chars().next().is_some_and(|c| c.is_ascii_digit());
                    if !ident.is_empty() && !literal && !declared(&ident) {
                        problems.push(format!("{describe}: `{ident}` in the bound is not a const or override"));
                    }
                    if !(c.is_whitespace() || "+-*/()".contains(c)) {
                        problems.push(format!("{describe}: `{c}` in the bound"));
                    }
                    ident.clear();
                }
            }
        }
        if parts[2] != format!("{name}++") {
            problems.push(format!("{describe}: the step is not `{name}++`"));
        }
        let after = open + header.len() + 2;
        let Some(body) = s[after..].find('{').and_then(|j| bracketed(&s, after + j, '{', '}')) else {
            problems.push(format!("{describe}: no body"));
            continue;
        };
        for i in word_at(body, name) {
            // Past closing parentheses (`(i) = 0u` assigns `i`); before
            // opening ones (`&(i)` takes its address).
            let next = body[i + name.len()..].trim_start_matches(|c: char| c == ')' || c.is_whitespace());
            let prev = body[..i].trim_end_matches(|c: char| c == '(' || c.is_whitespace());
            let assigned = ["++", "--", "+=", "-=", "*=", "/=", "%=", "&=", "|=", "^=", "<<=", ">>="]
                .iter()
                .any(|op| next.starts_with(op))
                || (next.starts_with('=') && !next.starts_with("=="))
                || (prev.ends_with('&') && !prev.ends_with("&&"));
            if assigned {
                problems.push(format!("{describe}: the body changes `{name}`"));
            }
        }
    }
    problems
}

#[test]
fn files_compiled_without_loop_bounding_have_only_counted_loops() {
    // The check must be able to fail.
    let bad = [
        ("fn f() { loop { break; } }", "a `loop`"),
        ("fn f() { var i = 0u; while i < 4u { i++; } }", "a `while`"),
        ("struct F { n: u32 } var<private> frame: F; fn f() { for (var i = 0u; i < frame.n; i++) {} }", "not a const"),
        ("const N: u32 = 4u; fn f() { for (var i = 0u; i < N; i++) { i = 0u; } }", "changes"),
        ("const N: u32 = 4u; fn f() { for (var i = 0u; i < N; i += 2u) {} }", "step"),
        ("const N: u32 = 4u; fn f() { for (var i = 0u; N > i; i++) {} }", "condition"),
        ("fn f() { for (var i = 0u; i <= 4294967295u; i++) {} }", "condition"),
        ("const N: u32 = 4u; fn f() { for (var i = 0u; i < N; i++) { (i) = 0u; } }", "changes"),
        (
            "fn g(p: ptr<function, u32>) {} const N: u32 = 4u; fn f() { for (var i = 0u; i < N; i++) { g(&(i)); } }",
            "changes",
        ),
        ("const N: u32 = 4u; fn f() { var N = 2u; for (var i = 0u; i < N; i++) { N++; } }", "not a const"),
        ("fn f() { // note\rloop { break; } }", "a `loop`"),
    ];
    for (source, why) in bad {
        let problems = uncounted_loops(source);
        assert!(problems.iter().any(|p| p.contains(why)), "{source:?}: expected {why:?}, got {problems:?}");
    }
    let good = "const N: u32 = 4u; override M: u32 = 2u;\n// a comment: loop while\nfn f() -> u32 { var s = 0u;\n for (var i = 1u; i < (N + M) / 2u; i++) { for (var j = 0u; j < M; j++) { s += max(i, 1u) * (j) + select(0u, 1u, s > 0u && (i == j)); } }\n return s; }";
    assert_eq!(uncounted_loops(good), Vec::<String>::new());
    assert!(!shaders::COUNTED_LOOPS.is_empty());
    for name in shaders::COUNTED_LOOPS {
        let source = shaders::compose(name).unwrap();
        let loops = word_at(&strip_comments(&source), "for").len();
        let problems = uncounted_loops(&source);
        assert!(problems.is_empty(), "{name}: loops that naga's bounding must keep:\n{}", problems.join("\n"));
        println!("{name}: {loops} counted loops");
    }
}
