"""Train a 30-min localiser on data/pix/stack (cache), then put it into a copy of p16's checkpoint."""
import json, shutil, sys
from pathlib import Path
import torch
sys.path.insert(0, "/work/main")
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.pipeline import run_assets, checkpoint as ck
from meco_policy.pipeline.configuration_policy import PolicyConfig, CPU_RECIPE
torch.set_num_threads(1)
minutes = float(sys.argv[1])
cfg = MecoConfig.create("tiny", "fastwam", **CPU_RECIPE, **{"localiser.train_minutes": minutes})
folder = run_assets.ensure_localiser(Path("data/pix/stack"), cfg, PolicyConfig().camera, 0)
print("localiser", folder, json.loads((folder / "localiser_log.json").read_text())["held_out_mm"])
src = Path("runs/p16-fastwam-patch6-b16")
dst = Path(f"runs/p16-loc{int(minutes)}")
if not dst.exists():
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("eval"))
ckdir = dst / "checkpoints" / (dst / "checkpoints" / "latest").read_text().strip()
for name in ("localiser.safetensors", "localiser_log.json"):
    shutil.copyfile(folder / name, ckdir / name)
man = json.loads((ckdir / "manifest.json").read_text())
for name in ("localiser.safetensors", "localiser_log.json"):
    man["files"][name] = {"sha256": ck._sha256(ckdir / name), "bytes": (ckdir / name).stat().st_size}
(ckdir / "manifest.json").write_text(json.dumps(man, indent=2, sort_keys=True) + "\n")
print("wrote", ckdir)
