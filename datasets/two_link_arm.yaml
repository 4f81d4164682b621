# Two-link manipulator with time-varying viscous + Coulomb friction (book 8.1-8.5),
# excited by random sums of sines on both joint torques. Angles from the horizontal:
# the initial box is around the hanging position q1 = -pi/2, q2 = 0.
# Needs `torchdnn.plants.arm` imported (it registers "two-link-arm").
name: two_link_arm
plant: two-link-arm
params: {m1: 1.53, m2: 1.53, l1: 0.365, l2: 0.365, g: 9.81, friction: exact, w: 2.0}
x0: {low: [-2.07, -0.5, -1.0, -1.0], high: [-1.07, 0.5, 1.0, 1.0]}
horizon: 10.0
dt: 0.002
sample_period: 0.02
noise_std: 0.001
excitation:
  - {kind: sines, amplitude: [4.0, 1.5], n_sines: 3, freq: [0.1, 1.0]}
n_trajectories: 32
split: {train: 0.75, val: 0.125, test: 0.125}
seed: 0
units: {x: "rad, rad, rad/s, rad/s", y: "rad, rad, rad/s, rad/s", u: "N m"}
