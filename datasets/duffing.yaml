# Double-well Duffing oscillator (book 7.7) without the cos(w t) forcing (q = 0), so that
# x' = f(x) + (0, u); the excitation replaces the forcing as the input.
name: duffing
plant: duffing
params: {p1: 1.1, p2: 1.0, p: 0.4, q: 0.0, w: 1.8, sign_linear: 1.0}
x0: {low: [-1.5, -1.5], high: [1.5, 1.5]}
horizon: 10.0
dt: 0.01
sample_period: 0.05
noise_std: 0.01
excitation:
  - {kind: sines, amplitude: 1.5, n_sines: 3, freq: [0.05, 0.4]}
  - {kind: chirp, amplitude: 0.5, f0: 0.05, f1: 1.0}
n_trajectories: 48
split: {train: 0.75, val: 0.125, test: 0.125}
seed: 0
units: {x: "-", y: "-", u: "-"}
