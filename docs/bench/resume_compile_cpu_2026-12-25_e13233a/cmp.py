import json, sys, math
def load(p): return [json.loads(l) for l in open(p)]
a, b = load(sys.argv[1]), load(sys.argv[2])
n = min(len(a), len(b)); worst = 0; diffs = 0; keys = 0
for ra, rb in zip(a[:n], b[:n]):
    for k in ra:
        if k.startswith(("time/", "fps/")) or k not in rb or not isinstance(ra[k], (int, float)): continue
        keys += 1
        x, y = ra[k], rb[k]
        if x != y and not (isinstance(x, float) and math.isnan(x) and math.isnan(y)):
            diffs += 1; worst = max(worst, abs(x - y) / max(abs(x), 1e-12))
print(f"{sys.argv[1]} vs {sys.argv[2]}: {n} iterations, {keys} values compared, {diffs} differ, max rel diff {worst:.3g}")
