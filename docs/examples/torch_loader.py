"""simloop data in a PyTorch model of your own: a DataLoader over generated scenes.

Run: python docs/examples/torch_loader.py
"""

import torch
from torch.utils.data import DataLoader

import simloop

samples = simloop.generate("highway:merge", samples=200, seed=0)
loader = DataLoader(
    simloop.TorchDataset(samples, split="train"),
    batch_size=32,
    shuffle=True,
    collate_fn=simloop.collate,
    generator=torch.Generator().manual_seed(0),
)
# The focal agent's future as constant velocity plus a learned linear correction (zero at first)
model = torch.nn.Linear(2 * samples.obs_frames, 2 * samples.fut_frames)
torch.nn.init.zeros_(model.weight), torch.nn.init.zeros_(model.bias)
optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
steps = torch.arange(1, samples.fut_frames + 1)[None, :, None]
for epoch in range(3):
    for batch in loader:
        obs, fut = batch["obs"][:, 0], batch["fut"][:, 0]  # [B, To, 2], [B, Tf, 2], metres
        constant_velocity = obs[:, -1:] + (obs[:, -1:] - obs[:, -2:-1]) * steps
        guess = constant_velocity + model((obs - obs[:, -1:]).flatten(1)).view_as(fut)
        loss = (guess - fut).norm(dim=-1).mean()  # ADE
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    cv = (constant_velocity - fut).norm(dim=-1).mean()
    print(f"epoch {epoch + 1}: last batch ADE {loss.item():.2f} m, constant velocity {cv:.2f} m")
