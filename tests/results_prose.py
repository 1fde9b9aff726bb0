#!/usr/bin/env python3
"""docs/RESULTS.md's hand-written prose against the generated tables beside it.

The tables of docs/RESULTS.md come from runs (scripts/results.py); the readings between them are
written by an engineer (docs/results/prose/*.md, inserted as they are). A regeneration that changes a
table must not leave the prose quoting the old figure. This test checks, for every prose file:

1. it stands in docs/RESULTS.md as it is, between its markers (`<!-- BEGIN prose NAME ... -->`):
   the page was regenerated, or the prose put back with `python3 scripts/results.py --prose-only`,
   after the prose was edited;
2. every number it quotes is a number of its part of the page (the linear plant, the shipped gains
   on the Saint-Venant plant, the identified design), less the prose itself: the tables and the
   generator's sentences; `<!-- also quotes: HEADING -->` adds the `## HEADING` section of another
   part. A quoted number matches when a number of the part, taken as it is or converted to the
   quoted unit (s -> min, m -> mm or cm, a fraction -> %), rounds to it at the precision it is quoted
   with (2.8 matches 2.75..2.85; 3 matches 2.5..3.5). Signs are ignored (the prose says "3 mm low"
   where the table says -3.0), and a range "95–109 mm" quotes both ends.
3. Numbers that are not results of the page's runs are declared in the file's closing comments:
   `<!-- not results (...): 4444; 375 s -->` for settings, the paper's claims and model parameters,
   `<!-- untabulated (...): 1.038 -->` for figures of runs the page does not repeat (the design
   work's sweeps, a test's bound), which therefore no regeneration checks. A declared item that no
   longer occurs in the prose is itself an error, so the lists cannot drift. Identifiers (pool 3,
   gate 2, S4, G21, Fig. 3, Eq. 10, issue 9, the 2 % band ...) are recognised and skipped.

The match is by value within the part, not by cell: a stale number may survive when it happens to
equal another figure of the same section at its precision. It cannot pass a number that the section no
longer holds anywhere.

Usage: results_prose.py ROOT            check (exit 1 naming every unmatched number)
       results_prose.py ROOT --can-fail self-test: a prose file with one quoted result changed must fail
"""
import glob
import os
import re
import sys

NUM = re.compile(r"(?<![\w.·])[−+-]?\d+(?:\.\d+)?(?:·10⁻?[⁰¹²³⁴⁵⁶⁷⁸⁹]+)?")
SUP = str.maketrans("⁰¹²³⁴⁵⁶⁷⁸⁹⁻", "0123456789-")
# A number after these words names a thing, not a figure.
IDENT_BEFORE = re.compile(
    r"(?:\b(?:pools?|gates?|Fig\.|Eq\.|issues?|Table|element|elements|row|rows|case|cases|step|steps"
    r"|S|G|P|N|δ|λ|Ts|pool-|x)\s?|[A-Z][a-z]*\s?\d*/)$"
)
IDENT_AFTER = re.compile(r"^(?:\s?(?:%\s?band|\s?x\s|th\b|st\b|nd\b|rd\b|-pool|\)\^|\^))")
NOT_RESULTS = re.compile(r"<!--\s*(?:not results|untabulated)[^:]*:(.*?)-->", re.S)
ALSO = re.compile(r"<!--\s*also quotes:(.*?)-->", re.S)
COMMENTS = re.compile(r"<!--.*?-->", re.S)


def value(tok):
    t = tok.replace("−", "-")
    if "·10" in t:
        mant, exp = t.split("·10")
        return float(mant) * 10 ** int(exp.translate(SUP))
    return float(t)


def decimals(tok):
    t = tok.split("·10")[0]
    return len(t.split(".")[1]) if "." in t else 0


def unit_after(text, end):
    m = re.match(r"\s?(mm/h|m/h|mm/s|m/s|l/s|rad/s|mm|cm|min|m|s|%|h)\b|\s?(%)", text[end:end + 8])
    return (m.group(1) or m.group(2)) if m else ""


def quoted_numbers(prose):
    """Every number the prose quotes: (token, value, decimals, unit, offset)."""
    body = COMMENTS.sub("", prose)
    out = []
    for m in NUM.finditer(body):
        before = body[max(0, m.start() - 12):m.start()]
        after = body[m.end():m.end() + 6]
        if IDENT_BEFORE.search(before) or IDENT_AFTER.match(after):
            continue
        if body[max(0, m.start() - 1):m.start()] in ("G", "S", "P"):
            continue
        tok = m.group(0)
        out.append((tok, abs(value(tok)), decimals(tok), unit_after(body, m.end()), m.start()))
    return out


def declared(prose):
    out = []
    for m in NOT_RESULTS.finditer(prose):
        out += [d.strip() for d in m.group(1).replace("\n", " ").split(";") if d.strip()]
    return out


def also_quoted(doc, prose):
    """The `## ` sections of other parts the prose names in `<!-- also quotes: HEADING; ... -->`."""
    text = ""
    for m in ALSO.finditer(prose):
        for h in (x.strip() for x in m.group(1).split(";") if x.strip()):
            at = doc.find("\n## " + h + "\n")
            if at < 0:
                raise SystemExit(f"results_prose: 'also quotes: {h}': no such section in docs/RESULTS.md")
            end = doc.find("\n## ", at + 4)
            text += doc[at:end if end >= 0 else len(doc)]
    return text


# The page's parts, each a study with its own tables: the linear plant, the shipped gains on the
# Saint-Venant plant, the identified design, the real conditions.
PART_STARTS = ("\n## The shipped gains on the Saint-Venant plant", "<!-- BEGIN identified-design section",
               "<!-- BEGIN real-conditions section")


def part_of(doc, prose):
    """The part of the page the prose stands in, less the prose."""
    at = doc.index(prose)
    starts = sorted([0] + [doc.find(s) for s in PART_STARTS if doc.find(s) >= 0] + [len(doc)])
    start = max(s for s in starts if s <= at)
    end = min(s for s in starts if s > at)
    return doc[start:end].replace(prose, "")


def candidates(part):
    vals = []
    for m in NUM.finditer(part):
        try:
            vals.append(abs(value(m.group(0))))
        except ValueError:
            pass
    return vals


def conversions(unit):
    if unit == "min":
        return (1.0, 1.0 / 60.0)
    if unit == "h":
        return (1.0, 1.0 / 3600.0, 1.0 / 60.0)
    if unit in ("mm", "mm/s", "mm/h"):
        return (1.0, 1000.0)
    if unit == "cm":
        return (1.0, 100.0, 0.1)
    if unit == "%":
        return (1.0, 100.0)
    return (1.0, 1000.0, 1.0 / 60.0)


def matches(q, vals):
    _, v, d, unit, _ = q
    half = 0.5 * 10 ** (-d)
    return any(abs(x * c - v) <= half * (1 + 1e-9) for x in vals for c in conversions(unit))


def check(doc, name, prose):
    errors = []
    stem = name[:-3] if name.endswith(".md") else name
    begin, end = f"<!-- BEGIN prose {stem} ", f"<!-- END prose {stem} -->"
    if begin not in doc or end not in doc:
        return [f"{name}: docs/RESULTS.md has no markers for it (regenerate: python3 scripts/results.py)"]
    a = doc.index("-->\n", doc.index(begin)) + 4
    if doc[a:doc.index(end)] != prose:
        return [f"{name}: does not stand in docs/RESULTS.md as it is (python3 scripts/results.py --prose-only)"]
    vals = candidates(part_of(doc, prose) + also_quoted(doc, prose))
    decl = declared(prose)
    body = COMMENTS.sub("", prose)
    declared_tokens = set()
    for d in decl:
        if d not in body:
            errors.append(f"{name}: declared not-a-result '{d}' does not occur in the prose")
        for m in NUM.finditer(d):
            declared_tokens.add(m.group(0).lstrip("+-−"))
    for q in quoted_numbers(prose):
        tok = q[0].lstrip("+-−")
        if tok in declared_tokens or matches(q, vals):
            continue
        line = body.count("\n", 0, q[4]) + 1
        ctx = body[max(0, q[4] - 30):q[4] + 20].replace("\n", " ")
        errors.append(f"{name}:{line}: '{q[0]}{(' ' + q[3]) if q[3] else ''}' is in no table of its section "
                      f"(…{ctx}…)")
    return errors


def main():
    root = sys.argv[1]
    doc = open(os.path.join(root, "docs", "RESULTS.md")).read()
    files = sorted(glob.glob(os.path.join(root, "docs", "results", "prose", "*.md")))
    if not files:
        sys.exit("results_prose: no prose files in docs/results/prose")
    if "--can-fail" in sys.argv:
        # Change the first quoted result of each file by a factor nothing in its section holds: every
        # file must then fail.
        for f in files:
            prose = open(f).read()
            vals = candidates(part_of(doc, prose) + also_quoted(doc, prose))
            qs = [q for q in quoted_numbers(prose) if matches(q, vals)]
            if not qs:
                print(f"results_prose --can-fail: {os.path.basename(f)} quotes no result to change")
                return 1
            tok, _, _, _, off = qs[0]
            body = COMMENTS.sub("", prose)
            at = prose.index(body[off:off + len(tok)], off) if off < len(prose) else off
            bad = prose[:at] + "987654.321" + prose[at + len(tok):]
            changed = doc.replace(prose, bad)
            if not check(changed, os.path.basename(f), bad):
                print(f"results_prose --can-fail: {os.path.basename(f)} with '{tok}' changed still passed")
                return 1
        print(f"results_prose --can-fail: every one of {len(files)} prose files fails with one result changed")
        return 0
    errors, n, n_decl = [], 0, 0
    for f in files:
        prose = open(f).read()
        qs = quoted_numbers(prose)
        vals = candidates(part_of(doc, prose) + also_quoted(doc, prose)) if prose in doc else []
        n += sum(1 for q in qs if matches(q, vals))
        n_decl += sum(1 for q in qs if not matches(q, vals))
        errors += check(doc, os.path.basename(f), prose)
    for e in errors:
        print(e)
    if errors:
        print(f"results_prose: {len(errors)} numbers of the prose are not in the tables beside it")
        return 1
    print(f"results_prose: {len(files)} prose files quote {n} numbers found in the tables beside them and "
          f"{n_decl} declared not results or untabulated")
    return 0


if __name__ == "__main__":
    sys.exit(main())
