# Controlled Lorenz system (book 7.1), chaotic parameters, small inputs on all states.
name: lorenz
plant: lorenz
params: {s: 10.0, r: 28.0, b: 2.6666666666666665}
x0: {low: [-10.0, -10.0, 15.0], high: [10.0, 10.0, 35.0]}
horizon: 4.0
dt: 0.002
sample_period: 0.01
noise_std: 0.05
excitation:
  - {kind: sines, amplitude: 5.0, n_sines: 3, freq: [0.1, 2.0]}
  - {kind: prbs, amplitude: 2.0, hold: 0.25, binary: true}
n_trajectories: 40
split: {train: 0.7, val: 0.15, test: 0.15}
seed: 0
units: {x: "-", y: "-", u: "-"}
