"""Record which configuration keys the reference implementation reads, and their defaults.

Parses (with `ast`, never importing or running it) a checkout of the reference (taldatech/lpwm):

- `models.py`: every keyword of `DLP.__init__` and its default;
- the training scripts (train_lpwm.py, train_dlp.py and their accelerate variants): every key
  read as ``config["key"]`` (required: the run fails without it) or as
  ``config.get("key", default)``; a default that is a name (``learned_feature_dim``) is
  recorded as ``{"same_as": name}`` (the scripts name those variables after their keys);
- what each script passes to ``DLP(...)``: the config key behind each keyword, or a literal.

The result, `tests/assets/reference_keys.json`, is what `tests/test_convert_keys.py` walks: every
key there must be mapped by the converter with the same default, ignored for a stated reason,
or refused.

    python scripts/reference_keys.py /path/to/lpwm-checkout --out tests/assets/reference_keys.json
"""
from __future__ import annotations

import argparse
import ast
import json
import subprocess
from pathlib import Path

SCRIPTS = ("train_lpwm.py", "train_dlp.py", "train_lpwm_accelerate.py", "train_dlp_accelerate.py")


def _value(node: ast.AST):
    try:
        v = ast.literal_eval(node)
    except ValueError:
        if isinstance(node, ast.Name):
            return {"same_as": node.id}
        raise
    return list(v) if isinstance(v, tuple) else v


def constructor_keywords(models_py: Path) -> dict[str, dict]:
    """{keyword: {"default": value, "line": n}} of `class DLP`'s `__init__`."""
    tree = ast.parse(models_py.read_text())
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == "DLP":
            init = next(n for n in node.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
            args = init.args.args[1:]
            defaults = init.args.defaults
            if len(args) != len(defaults):
                raise ValueError(f"{models_py}: DLP.__init__ has keywords without defaults")
            return {a.arg: {"default": _value(d), "line": d.lineno} for a, d in zip(args, defaults, strict=True)}
    raise ValueError(f"{models_py}: no class DLP")


def script_keys(script: Path) -> dict[str, dict]:
    """{key: {"required": bool, "default": value (when not required), "line": n}}."""
    out: dict[str, dict] = {}
    for node in ast.walk(ast.parse(script.read_text())):
        if (isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name)
                and node.value.id == "config" and isinstance(node.slice, ast.Constant)):
            out.setdefault(node.slice.value, {"required": True, "line": node.lineno})
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "get" and isinstance(node.func.value, ast.Name)
              and node.func.value.id == "config" and node.args
              and isinstance(node.args[0], ast.Constant)):
            default = _value(node.args[1]) if len(node.args) > 1 else None
            out[node.args[0].value] = {"required": False, "default": default, "line": node.lineno}
    return dict(sorted(out.items()))


def _dump(record: dict) -> str:
    """JSON with one line per key (small diffs when the reference changes)."""
    def table(d: dict, pad: str) -> str:
        rows = [f"{pad} {json.dumps(k)}: {json.dumps(v)}" for k, v in d.items()]
        return "{\n" + ",\n".join(rows) + f"\n{pad}}}"
    def per_script(name: str) -> str:
        body = ",\n".join(f"  {json.dumps(s)}: {table(k, '  ')}" for s, k in record[name].items())
        return f' {json.dumps(name)}: {{\n{body}\n }}'
    return ("{\n" f' "reference_commit": {json.dumps(record["reference_commit"])},\n'
            f' "constructor": {table(record["constructor"], "")},\n'
            f'{per_script("scripts")},\n{per_script("model_call")}\n}}\n')


def _config_read(node: ast.AST):
    """The key of ``config["key"]`` or ``config.get("key", ...)``, else None."""
    if (isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name)
            and node.value.id == "config" and isinstance(node.slice, ast.Constant)):
        return node.slice.value
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
            and isinstance(node.func.value, ast.Name) and node.func.value.id == "config"):
        return node.args[0].value
    return None


def model_call(script: Path) -> dict[str, dict]:
    """What the script passes to `DLP(...)`: {keyword: {"key": config key}} for a variable that
    holds a config read, {"value": v} for a literal."""
    tree = ast.parse(script.read_text())
    var_key = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            key = _config_read(node.value)
            if key is not None:
                var_key[node.targets[0].id] = key
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "DLP":
            out = {}
            for kw in node.keywords:
                if isinstance(kw.value, ast.Name) and kw.value.id in var_key:
                    out[kw.arg] = {"key": var_key[kw.value.id]}
                else:
                    out[kw.arg] = {"value": _value(kw.value)}
            return out
    raise ValueError(f"{script}: no DLP(...) call")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkout", type=Path, help="a checkout of taldatech/lpwm")
    ap.add_argument("--out", type=Path, required=True, help="JSON file to write")
    ap.add_argument("--commit", default="", help="the checkout's commit (default: git rev-parse)")
    a = ap.parse_args()
    commit = a.commit
    if not commit:
        try:
            commit = subprocess.run(["git", "-C", str(a.checkout), "rev-parse", "HEAD"], check=True,
                                    capture_output=True, text=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            commit = "unknown"
    record = {"reference_commit": commit,
              "constructor": constructor_keywords(a.checkout / "models.py"),
              "scripts": {s: script_keys(a.checkout / s) for s in SCRIPTS},
              "model_call": {s: model_call(a.checkout / s) for s in SCRIPTS}}
    a.out.write_text(_dump(record))
    print(f"wrote {a.out}: {len(record['constructor'])} constructor keywords, "
          + ", ".join(f"{s} {len(k)} keys" for s, k in record["scripts"].items()))


if __name__ == "__main__":
    main()
