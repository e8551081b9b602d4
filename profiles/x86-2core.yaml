# The default profile with this machine's device cost model (profiles/devices/x86-2core.yaml,
# measured by hierloc calibrate on a shared 2-core x86): what `--profile x86-2core --budget MS`
# runs with on a machine like the one it was measured on. Another board: calibrate it
# (hierloc calibrate ... --out devices/BOARD.yaml) and pass --device devices/BOARD.yaml.
base: default
name: x86-2core
governor:
  device: x86-2core
