"""Runs nlimb.learn.train.main() with per-update torch.compile counters logged to $DIAG_OUT (jsonl)."""
import json, os, sys, time, copy

def snapshot():
    from torch._dynamo.utils import counters
    return {k: dict(v) for k, v in counters.items()}

def delta(a, b):
    out = {}
    for k, v in b.items():
        for kk, vv in v.items():
            d = vv - a.get(k, {}).get(kk, 0)
            if d:
                out[f"{k}/{kk}"] = d
    return out

def main():
    import nlimb, nlimb.learn
    from nlimb.learn import ppo as ppo_mod, train
    print(f"DIAG nlimb={nlimb.__file__} learn={nlimb.learn.__file__}", file=sys.stderr, flush=True)
    path = os.environ.get("DIAG_OUT")
    state = {"last": snapshot(), "n": 0, "t": time.perf_counter()}
    orig = ppo_mod.PPO.update

    def update(self):
        s0 = snapshot(); t0 = time.perf_counter()
        pre = delta(state["last"], s0)
        out = orig(self)
        s1 = snapshot(); t1 = time.perf_counter()
        state["n"] += 1
        rec = {"update_call": state["n"], "update_s": t1 - t0, "before_update": pre, "in_update": delta(s0, s1), "capacity": state.get("cap"),
               "stats": {k: out[k] for k in ("policy_loss", "value_loss", "kl", "grad_norm") if k in out}}
        state["last"] = s1
        if path:
            with open(path, "a") as f:
                f.write(json.dumps(rec) + "\n")
        return out

    ppo_mod.PPO.update = update
    orig_cap = ppo_mod.PPO._token_capacity
    def cap(self, indices):
        c = orig_cap(self, indices)
        state["cap"] = c
        return c
    ppo_mod.PPO._token_capacity = cap
    return train.main()

if __name__ == "__main__":
    sys.exit(main())
