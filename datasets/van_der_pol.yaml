# Modified Van der Pol oscillator (Ricalde & Sanchez eq. 32) with the time forcing off
# (a = 0) so that the plant is autonomous given u: x' = f(x) + u, both states actuated.
name: van_der_pol
plant: van-der-pol
params: {mu: 0.5, a: 0.0, w: 1.1, umax: 5.0}
x0: {low: [-2.0, -2.0], high: [2.0, 2.0]}
horizon: 10.0
dt: 0.01
sample_period: 0.05
noise_std: 0.01
excitation:
  - {kind: sines, amplitude: 0.6, n_sines: 3, freq: [0.05, 0.5]}
  - {kind: prbs, amplitude: 0.2, hold: 1.0, binary: false}
n_trajectories: 48
split: {train: 0.75, val: 0.125, test: 0.125}
seed: 0
units: {x: "-", y: "-", u: "-"}
