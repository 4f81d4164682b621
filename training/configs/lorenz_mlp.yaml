# MLP neural ODE on the Lorenz dataset with adjoint backprop (short 10-sample windows).
dataset: {recipe: datasets/lorenz.yaml, dir: datasets/generated/lorenz}
model: {kind: mlp, hidden: 64, depth: 2}
windows: {length: 10, stride: 5, batch_size: 64}
train: {mode: free-run, adjoint: true, lr: 0.01, max_epochs: 20, patience: 5}
eval: {baselines: [linear]}
name: mlp_lorenz
out: runs/train-lorenz
