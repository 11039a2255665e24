"""pourfeel's quick exit skips the collector's passes, not the teardown: files are still flushed."""

import subprocess
import sys
import textwrap


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)


def test_a_file_left_open_is_still_written_at_exit(tmp_path):
    path = tmp_path / "left_open.txt"
    res = _run(f"""
        from pourfeel import fastexit
        fastexit.register()
        f = open({str(path)!r}, "w")
        f.write("written " * 1000)  # buffered, never flushed nor closed here
        """)
    assert res.returncode == 0, res.stderr
    assert path.read_text() == "written " * 1000


def test_register_adds_one_exit_handler_however_often_it_is_called():
    res = _run("""
        import atexit
        from pourfeel import fastexit
        n = atexit._ncallbacks()
        fastexit.register(); fastexit.register()
        print(atexit._ncallbacks() - n)
        """)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "1"


def test_the_collector_passes_are_skipped_at_exit():
    # an object in a reference cycle is finalised by the exit's collection, and not after register()
    code = """
        import gc
        from pourfeel import fastexit
        {register}
        class Cyclic:
            def __del__(self):
                print("finalised", flush=True)
        a = Cyclic(); a.me = a
        del a
        gc.disable()  # nothing collects it before the exit
        """
    plain, quick = _run(code.format(register="")), _run(code.format(register="fastexit.register()"))
    assert plain.returncode == 0 and quick.returncode == 0, plain.stderr + quick.stderr
    assert "finalised" in plain.stdout and "finalised" not in quick.stdout
