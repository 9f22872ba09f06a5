"""`jaxetc reproduce`, `sweep`, `tune`, `bench` (filled in by their modules)."""


def add_parsers(sub):
    for modname in ("_reproduce", "_sweep", "_tune", "_bench"):
        try:
            mod = __import__(f"jaxetc.{modname}", fromlist=["add_parser"])
        except ImportError:
            continue
        mod.add_parser(sub)
