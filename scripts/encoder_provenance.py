"""Writes <encoder>.provenance.toml beside an encoder made by `mcr pretrain`: the commands, data,
commit, sha256, steps, losses and times, read from the run's curves.json.

usage: encoder_provenance.py RUN_OUT.safetensors DEST.safetensors COMMIT
"""
import hashlib, json, sys
from pathlib import Path
run, dest, commit = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
c = json.loads((run.with_suffix(".pretrain") / "curves.json").read_text())
last = lambda k: sum(c[k][-50:]) / len(c[k][-50:])
first = lambda k: sum(c[k][:50]) / len(c[k][:50])
digest = hashlib.sha256(dest.read_bytes()).hexdigest()
cfg = c["config"]
objectives = ",".join(n for k, n in (("dynamics", "dyn"), ("action", "act"), ("tcl", "tcl")) if cfg["objectives"][k])
text = f'''# Provenance of {dest.name}, written by scripts/pretrain-encoder.sh.
file = "{dest.name}"
sha256 = "{digest}"
bytes = {dest.stat().st_size}
format = "safetensors, fp32, torchvision ResNet-18 state_dict names (no fc)"
commit = "{commit}"
mcr_version = "{c['mcr_version']}"
commands = [
  "mcr dataset --episodes 300 --first-seed 20000 --out runs/pretrain-data",
  "mcr pretrain --data runs/pretrain-data --backbone resnet18 --out runs/pretrain/{run.name} --steps {c['steps_done']} --batch {cfg['batch']} --lr {cfg['learning_rate']} --objectives {objectives} --seed {cfg['seed']} --precision {'bf16' if cfg['bf16'] else 'fp32'}",
]
dataset_seeds = "20000-20299"
dataset_episodes = {c['episodes']}
dataset_steps = {c['data_steps']}
dataset_sha256 = "{c['data_sha256']}"
steps = {c['steps_done']}
batch = {cfg['batch']}
learning_rate = {cfg['learning_rate']}
bf16 = {str(cfg['bf16']).lower()}
# Wall time from the first step to the last (a paused run counts its pause), and the steps' own.
pretrain_seconds = {c['seconds']:.0f}
step_seconds = {sum(c['step_seconds']):.0f}
# Mean of the first and the last 50 steps.
losses_first = {{ tcl = {first('tcl'):.4f}, dyn = {first('dynamics'):.4f}, act = {first('action'):.4f} }}
losses_final = {{ tcl = {last('tcl'):.4f}, dyn = {last('dynamics'):.4f}, act = {last('action'):.4f} }}
'''
dest.with_suffix(".provenance.toml").write_text(text)
print(text)
