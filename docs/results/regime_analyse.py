import json, sys, collections
import numpy as np
from scipy import stats
rows = [json.loads(l) for f in sys.argv[1:] for l in open(f)]
by = collections.defaultdict(dict)
for r in rows:
    by[r["tag"]].setdefault(r["est"], {})[r["seed"]] = r["rmse"]
for tag, d in by.items():
    print("==", tag)
    for e, v in d.items():
        a = np.array(list(v.values()))
        print(f"  {e:10s} n={a.size} mean {a.mean():.3f} median {np.median(a):.3f} min {a.min():.2f} max {a.max():.2f}")
    if "fastslam1" in d:
        for e in d:
            if e == "fastslam1": continue
            s = sorted(set(d[e]) & set(d["fastslam1"]))
            x = np.array([d[e][k] for k in s]); y = np.array([d["fastslam1"][k] for k in s])
            diff = x - y
            lr = np.log(x / y)
            t = stats.t.ppf(0.975, len(s) - 1)
            ci = (diff.mean() - t * diff.std(ddof=1) / np.sqrt(len(s)), diff.mean() + t * diff.std(ddof=1) / np.sqrt(len(s)))
            w = stats.wilcoxon(x, y).pvalue if len(s) > 5 else float("nan")
            print(f"  {e:10s} - fs1: mean diff {diff.mean():+.3f} 95% CI [{ci[0]:+.3f}, {ci[1]:+.3f}]  median log-ratio {np.median(lr):+.3f}  wins {np.sum(diff<0)}/{len(s)}  wilcoxon p {w:.2g}")
