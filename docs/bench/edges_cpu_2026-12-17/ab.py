import subprocess, sys, statistics
terrain = sys.argv[1]
py = "/work/main/.venv/bin/python"
procs = {
    "base": subprocess.Popen([py, "/tmp/ab/worker.py", "/work/main/.base", terrain], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env={"PYTHONPATH": "/tmp/nlimb-src-base", "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}),
    "head": subprocess.Popen([py, "/tmp/ab/worker.py", "/work/main", terrain], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env={"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}),
}
for p in procs.values():
    while p.stdout.readline().strip() != "ready":
        pass
STAGES = {"articulation": 10, "contacts": 10, "step": 3}
for what in (sys.argv[3].split(",") if len(sys.argv) > 3 else STAGES):
    n = STAGES[what]
    res = {k: [] for k in procs}
    ratios = []
    for rnd in range(int(sys.argv[2])):
        pair = {}
        for k, p in procs.items():
            p.stdin.write(f"{what} {n}\n"); p.stdin.flush()
            pair[k] = float(p.stdout.readline())
            res[k].append(pair[k])
        ratios.append(pair["head"] / pair["base"])
    print(f"{terrain} {what:12s} base best {min(res['base']):.3f} ms, head best {min(res['head']):.3f} ms; "
          f"head/base: ratio of bests {min(res['head']) / min(res['base']):.3f}, median of paired ratios {statistics.median(ratios):.3f} ({len(ratios)} rounds)", flush=True)
for p in procs.values():
    p.stdin.close(); p.wait()
