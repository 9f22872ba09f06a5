"""Start-up: importing jaxetc configures nothing and the first run configures JAX; what the CLI checks before
its heavy imports and what XLA/JAX would abort under (XLA flags, address-space limit, a missing backend, a removed
current folder, a read-only home) is one line; an interrupted import leaves nothing half imported; and what
`import jaxetc` gives: every name of `__all__` resolves (here, as the package's import surface, not one
component's)."""

import pytest


def test_importing_configures_nothing_and_the_first_run_configures_jax():
    """Issue 18: no global side effect on import; JAX is configured by the first simulation (x64, one XLA host device
    per core, set before the backend starts)."""
    import os
    import subprocess
    import sys

    code = (
        "import os, sys\n"
        "import jaxetc, jaxetc.sim, jaxetc.sim.run, jaxetc.stats.driver, jaxetc.studies.compare\n"
        "assert 'XLA_FLAGS' not in os.environ, os.environ.get('XLA_FLAGS')\n"
        "import jax\n"
        "assert not jax.config.jax_enable_x64\n"
        "r = jaxetc.monte_carlo('paper-21b', samples=20, horizon=1.0)\n"
        "n = len(os.sched_getaffinity(0))\n"
        "assert jax.config.jax_enable_x64 and len(jax.devices()) == n, (jax.config.jax_enable_x64, jax.devices(), n)\n"
        "print('ok', r.samples)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXETC_NO_HOST_DEVICES", "JAX_ENABLE_X64")}
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and p.stdout.startswith("ok"), p.stderr[-2000:]


def test_all_names_resolve_and_include_the_base_classes():
    import jaxetc

    for name in jaxetc.__all__:
        assert getattr(jaxetc, name) is not None, name
    assert {"Rule", "Figure", "Executor", "register_rule", "register_figure", "guarantee", "compare"} <= set(
        jaxetc.__all__
    )


def test_an_interrupted_import_leaves_nothing_half_imported(tmp_path, monkeypatch):
    """A package whose import is interrupted after its first submodule (as cvxpy's by Ctrl-C): nothing of it stays
    in sys.modules, so the next import runs afresh (it had left 'cvxpy' without its attributes for good)."""
    import sys

    from jaxetc.imports import import_whole

    pkg = tmp_path / "halfpkg"
    pkg.mkdir()
    (pkg / "a.py").write_text("X = 1\n")
    (pkg / "__init__.py").write_text(
        "import os\nfrom . import a\nif os.environ.get('HALF'):\n    raise KeyboardInterrupt\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("HALF", "1")
    with pytest.raises(KeyboardInterrupt):
        import_whole("halfpkg")
    assert "halfpkg" not in sys.modules and "halfpkg.a" not in sys.modules
    monkeypatch.delenv("HALF")
    assert import_whole("halfpkg").a.X == 1
    for k in ("halfpkg", "halfpkg.a"):
        sys.modules.pop(k, None)


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "paper-21b", "--z0", "1,2"],
        ["simulate", "paper-21b", "--z0", "1,2,3,4,5,6", "--dt", "1e-9"],
        ["simulate", "paper-21b", "--z0", "1,a"],
        ["evaluate", "paper-21b", "--z0-file", "no-such-file.csv"],
        ["sweep", "donkers2012"],
        ["evaluate", "paper-21b", "--mode", "nonesuch"],
    ],
)
def test_bad_inputs_are_refused_before_the_heavy_imports(tmp_path, argv):
    """Refused without importing JAX or cvxpy (which took 2-8 s): checked in a fresh process."""
    import subprocess
    import sys

    code = (
        "import sys; from jaxetc.cli import main; rc = main(sys.argv[1:]); "
        "print(rc, 'jax' in sys.modules, 'cvxpy' in sys.modules)"
    )
    p = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert p.stdout.split() == ["2", "False", "False"], (p.stdout, p.stderr[-500:])
    assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("jaxetc: error: ")


@pytest.mark.slow
@pytest.mark.parametrize(
    "flags, match",
    [
        ("--xla_no_such_flag=1", r"XLA_FLAGS: XLA does not start with '--xla_no_such_flag=1'"),
        (
            "--xla_force_host_platform_device_count=abc",
            r"XLA_FLAGS: --xla_force_host_platform_device_count expects a positive",
        ),
        ("--xla_force_host_platform_device_count=0", r"expects a positive integer, got '0'"),
    ],
)
def test_xla_flags_xla_would_abort_on_are_one_line(tmp_path, flags, match):
    import os
    import re
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": flags}
    env.pop("JAXETC_XLA_FLAGS_CHECKED", None)
    p = subprocess.run(
        [sys.executable, "-m", "jaxetc", "evaluate", "paper-21b", "--samples", "8", "--horizon", "0.2", "--quiet"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and re.search(match, lines[0]), p.stderr[-1500:]


def test_an_address_space_limit_xla_would_abort_under_is_one_line(tmp_path):
    """`ulimit -v` of 1.5 GiB: XLA aborts (pthread_create failed) without the check; with it, one line and exit 2, and a
    design (no XLA backend) still runs."""
    import shlex
    import subprocess
    import sys

    from jaxetc.sim.jaxconf import MIN_ADDRESS_SPACE

    def run(*argv):
        # the limit set by the shell, not by a preexec_fn (a fork of this multithreaded process running Python)
        cmd = f"ulimit -v {int(1.5 * 2**20)} && exec {shlex.quote(sys.executable)} -m jaxetc " + shlex.join(argv)
        return subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, cwd=tmp_path, timeout=300)

    p = run("evaluate", "paper-21b", "--samples", "8", "--horizon", "0.2", "--quiet")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "ulimit -v" in lines[0], p.stderr[-1500:]
    assert f"{MIN_ADDRESS_SPACE / 2**30:.0f} GiB" in lines[0]
    assert run("design", "donkers2012", "--json").returncode == 0


def _fresh(argv, tmp_path, env=None, cwd=None):
    import os
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, "-m", "jaxetc", *argv],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, **(env or {})},
        cwd=cwd or tmp_path,
    )


def test_a_backend_that_is_not_here_is_one_line(tmp_path):
    p = _fresh(
        ["evaluate", "paper-21b", "--samples", "8", "--horizon", "0.2", "--quiet"],
        tmp_path,
        env={"JAX_PLATFORMS": "cuda"},
    )
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "JAX_PLATFORMS='cuda': JAX cannot start" in lines[0], p.stderr[
        -800:
    ]


def test_a_removed_current_folder_is_one_line(tmp_path):
    import os
    import subprocess
    import sys

    gone = tmp_path / "gone"
    gone.mkdir()
    code = (
        f"import os, sys; os.chdir({str(gone)!r}); os.rmdir({str(gone)!r}); from jaxetc.cli import main; "
        "sys.exit(main(['evaluate', 'paper-21b', '--samples', '8']))"
    )
    p = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    assert p.returncode == 2 and "the current folder no longer exists" in p.stderr, p.stderr[-800:]


@pytest.mark.slow
def test_a_read_only_home_gets_no_matplotlib_warning(tmp_path):
    # a home that cannot be written, even by root (CI's user): under /proc nothing can be created
    home = "/proc/jaxetc-no-such-home"
    p = _fresh(
        ["simulate", "paper-21b", "--z0", "1,0,0,0,0,0", "--horizon", "0.5", "--plot", str(tmp_path / "p.png")],
        tmp_path,
        env={"HOME": home, "JAXETC_CACHE_DIR": str(tmp_path / "cache"), "XDG_CACHE_HOME": "", "MPLCONFIGDIR": ""},
    )
    assert p.returncode == 0, p.stderr[-800:]
    assert "matplotlib" not in p.stderr.lower() and (tmp_path / "p.png").is_file(), p.stderr[-800:]
