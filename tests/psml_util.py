"""Helpers: build a one-method program around a rules block."""

from workbench.psml import Grammar


def program(rules: str, props: str = "", extra: str = "") -> str:
    return f"""grammar T {{
    {extra}
    method main() {{
        rules {{
            {rules}
        }}
    }}
}}"""


def derive(rules: str, tmp_path=None, props: str | None = None, values=None, extra: str = ""):
    base = None
    if props is not None:
        (tmp_path / "p.properties").write_text(props)
        base = tmp_path
    g = Grammar(program(rules, extra=extra), "t.psml", base_dir=base)
    return g.derive(values)
