"""``TerrainMaps``: the TorchRL transform that writes the policy's elevation + semantic maps."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from semloco import keys
from semloco.envs.catalogue import semantic_class_costs
from semloco.geometry import heading_to_world
from semloco.perception.fusion import SemanticFusion, SimulatedSegmenter
from semloco.perception.maps import DEFAULT_GRID, MapLayers, sample_map_layers
from semloco.perception.noise import SensorConfig, noisy_elevation

SOURCES = ("true", "sensor")
MODALITIES = ("both", "elevation", "semantic")


class TerrainMaps(Transform):
    """Local maps ``[*B, 2, 30, 24]`` (elevation, semantic cost) in the heading frame.

    Reads the env's raw state, ``keys.BASE_POSE`` and the obstacle slots ``keys.OBSTACLE_AABB``,
    ``OBSTACLE_HEIGHT``, ``OBSTACLE_COST``, ``OBSTACLE_VALID`` (and ``OBSTACLE_LABEL`` for the
    sensor source), and writes

    * ``keys.MAPS_TRUE``: ground truth from :func:`~semloco.perception.sample_map_layers`
      (height above the floor in m, fragility of the covering object), for a privileged critic;
    * ``keys.MAPS``: what the policy sees. ``source="true"``: the ground truth.
      ``source="sensor"``: the simulated perception pipeline of ``sensor``: noisy elevation with
      edge dropouts, and the semantic cost of a :class:`SemanticFusion` grid fed by a
      :class:`SimulatedSegmenter`, one frame every ``sensor.update_period`` steps, seen
      ``sensor.latency_steps`` steps late, held in between. Both channels of a frame are in the
      heading frame of the pose at which it was captured.

    ``map_pose_key`` (optional) also writes the world pose ``[*B, 3]`` whose heading frame
    ``keys.MAPS`` is in: the capture pose of the shown frame (the current pose for ground truth),
    for consumers such as the foothold planner that place a held, delayed map in the world.

    ``modality`` zeroes a channel of ``keys.MAPS`` for ablations: ``"elevation"`` (no semantic
    map), ``"semantic"`` (no elevation map) or ``"both"``. ``keys.MAPS_TRUE`` always has both.

    The sensor pipeline is stateful (step counters, held frames, the latency queue, the fusion
    grid, one ``torch.Generator`` seeded by ``sensor.seed``); envs flagged in ``"_reset"`` start
    afresh: empty fusion grid, a frame captured at the reset pose shown from the first step.
    It therefore runs inside an env only (``reset``/``step``); ``forward`` on a bare
    TensorDict serves the stateless ``source="true"``.

    Example:
        >>> env = TransformedEnv(base_env, TerrainMaps(source="sensor",
        ...                                            sensor=SensorConfig.realistic()))
        >>> td = env.reset()
        >>> td[keys.MAPS].shape, td[keys.MAPS_TRUE].shape      # base_env.batch_size == (N,)
        (torch.Size([N, 2, 30, 24]), torch.Size([N, 2, 30, 24]))
    """

    def __init__(
        self,
        source: str = "true",
        modality: str = "both",
        sensor: SensorConfig | None = None,
        class_cost: torch.Tensor | None = None,
        map_pose_key: str | None = None,
    ):
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
        if modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
        in_keys = [keys.BASE_POSE, keys.OBSTACLE_AABB, keys.OBSTACLE_HEIGHT, keys.OBSTACLE_COST,
                   keys.OBSTACLE_VALID]
        if source == "sensor":
            in_keys.append(keys.OBSTACLE_LABEL)
        out_keys = [keys.MAPS, keys.MAPS_TRUE] + ([map_pose_key] if map_pose_key else [])
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.map_pose_key = map_pose_key
        self.source = source
        self.modality = modality
        self.sensor = SensorConfig() if sensor is None else sensor
        self.class_cost = semantic_class_costs() if class_cost is None else class_cost
        if self.class_cost.ndim != 1 or self.class_cost.shape[0] < 2:
            raise ValueError(f"class_cost must be [C] with C >= 2, got shape {tuple(self.class_cost.shape)}")
        self.grid = DEFAULT_GRID
        self._point_grid = DEFAULT_GRID.subdivided(self.sensor.points_per_cell)
        self._channel_mask = torch.tensor(
            {"both": [1.0, 1.0], "elevation": [1.0, 0.0], "semantic": [0.0, 1.0]}[modality]
        ).view(1, 2, 1, 1)
        # Sensor-pipeline state, allocated on the first reset for the env's batch and device.
        self._num_envs: int | None = None
        self._generator: torch.Generator | None = None
        self._counter: torch.Tensor | None = None
        self._frames: torch.Tensor | None = None  # [latency + 1, N, 2, X, Y] ring of held frames
        self._frame_poses: torch.Tensor | None = None  # [latency + 1, N, 3] their capture poses
        self._fusion: SemanticFusion | None = None
        self._segmenter: SimulatedSegmenter | None = None

    # ------------------------------------------------------------------ ground truth
    def _ground_truth(self, td: TensorDictBase, ids: torch.Tensor | None = None
                      ) -> tuple[MapLayers, torch.Tensor]:
        """The ground-truth layers and maps ``[N, 2, X, Y]``; with ``ids`` (env indices), of those
        envs only, ``[M, …]``."""
        k = td.get(keys.OBSTACLE_VALID).shape[-1]
        rows = (lambda x: x) if ids is None else (lambda x: x.index_select(0, ids))
        get = lambda key, *shape: rows(td.get(key).reshape(-1, *shape))
        layers = sample_map_layers(
            get(keys.BASE_POSE, 3),
            get(keys.OBSTACLE_AABB, k, 4),
            get(keys.OBSTACLE_HEIGHT, k),
            get(keys.OBSTACLE_COST, k),
            get(keys.OBSTACLE_VALID, k),
            get(keys.OBSTACLE_LABEL, k) if self.source == "sensor" else None,
            self.grid,
        )
        return layers, torch.stack([layers.height, layers.cost], dim=1)

    def _write(self, td: TensorDictBase, maps: torch.Tensor, maps_true: torch.Tensor,
               map_pose: torch.Tensor | None = None) -> TensorDictBase:
        pose = td.get(keys.BASE_POSE)
        batch = pose.shape[:-1]
        if self.modality != "both":
            maps = maps * self._channel_mask.to(maps)
        elif maps is maps_true:  # two keys, two tensors: editing one must not change the other
            maps = maps.clone()
        td.set(keys.MAPS, maps.reshape(batch + maps.shape[1:]))
        td.set(keys.MAPS_TRUE, maps_true.reshape(batch + maps_true.shape[1:]))
        if self.map_pose_key:
            td.set(self.map_pose_key, pose.clone() if map_pose is None else map_pose.reshape(pose.shape))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.source == "sensor":
            raise RuntimeError(
                "TerrainMaps(source='sensor') is stateful (held frames, latency, fusion) and runs "
                "only inside an env's reset/step; use source='true' on bare TensorDicts"
            )
        _, maps_true = self._ground_truth(next_tensordict)
        return self._write(next_tensordict, maps_true, maps_true)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Maps for a bare TensorDict (replay buffers, offline use): ground-truth source only."""
        return self._call(tensordict)

    # ------------------------------------------------------------------ sensor pipeline
    def _ensure_state(self, n: int, dtype: torch.dtype, device) -> bool:
        """Allocate the pipeline state for ``n`` envs; True if it was (re)allocated."""
        if self._num_envs == n and self._counter is not None and self._counter.device == torch.device(device):
            return False
        cfg = self.sensor
        if self._generator is None or self._generator.device != torch.device(device):
            self._generator = torch.Generator(device=device).manual_seed(cfg.seed)
        self._num_envs = n
        self._counter = torch.zeros(n, dtype=torch.long, device=device)
        self._frames = torch.zeros((cfg.latency_steps + 1, n, 2) + self.grid.shape, dtype=dtype, device=device)
        self._frame_poses = torch.zeros(cfg.latency_steps + 1, n, 3, dtype=dtype, device=device)
        self._fusion = SemanticFusion(
            n, self.class_cost.to(device=device, dtype=dtype), grid_size=cfg.fusion_grid_size,
            resolution=self.grid.resolution, min_probability=cfg.fusion_min_probability,
            device=device, dtype=dtype,
        )
        self._segmenter = SimulatedSegmenter.with_accuracy(
            cfg.segmenter_accuracy, self.class_cost.shape[0], dtype=dtype, device=device
        )
        return True

    def _capture(self, td: TensorDictBase, layers: MapLayers, ids: torch.Tensor) -> torch.Tensor:
        """One perception frame ``[M, 2, X, Y]`` for the envs ``ids``, fused into their grids;
        ``layers`` holds the ground truth of those envs only."""
        cfg = self.sensor
        k = td.get(keys.OBSTACLE_VALID).shape[-1]
        pose = td.get(keys.BASE_POSE).reshape(-1, 3).index_select(0, ids)
        m = pose.shape[0]
        elevation, _ = noisy_elevation(layers.height, cfg, self._generator)

        if cfg.points_per_cell == 1:
            labels = layers.label
        else:  # the class under every sub-cell point
            pick = lambda key, *shape: td.get(key).reshape(-1, k, *shape).index_select(0, ids)
            labels = sample_map_layers(
                pose, pick(keys.OBSTACLE_AABB, 4), pick(keys.OBSTACLE_HEIGHT), pick(keys.OBSTACLE_COST),
                pick(keys.OBSTACLE_VALID), pick(keys.OBSTACLE_LABEL), self._point_grid,
            ).label
        if bool((labels >= self.class_cost.shape[0]).any()) or bool((labels < 0).any()):
            raise ValueError(
                f"obstacle labels must index class_cost (0..{self.class_cost.shape[0] - 1}), "
                f"got values in [{int(labels.min())}, {int(labels.max())}]"
            )
        predicted = self._segmenter.predict(labels.reshape(m, -1), self._generator)
        centres = self._point_grid.cell_centres(pose.dtype, pose.device).reshape(1, -1, 2)
        points = heading_to_world(centres.expand(m, -1, -1), pose)
        probs = self._fusion.update_class_major(
            points, self._segmenter.log_likelihood_class_major(predicted), ids
        )
        if cfg.points_per_cell == 1:  # the points are the map's cell centres: read them back
            semantic = (self._fusion.class_cost @ probs).view((m,) + self.grid.shape)
        else:
            semantic = self._fusion.cost_map(pose, ids, self.grid)
        return torch.stack([elevation, semantic], dim=1)

    def _shown(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The frame of step ``t - latency`` and its capture pose."""
        ring = self._frames.shape[0]
        envs = torch.arange(self._num_envs, device=self._counter.device)
        slot = (self._counter + 1) % ring
        return self._frames[slot, envs], self._frame_poses[slot, envs]

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        pose = tensordict_reset.get(keys.BASE_POSE)
        n = pose.reshape(-1, 3).shape[0]
        fresh = self.source == "sensor" and self._ensure_state(n, pose.dtype, pose.device)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        ids = None if fresh or reset is None else reset.reshape(n, -1).any(-1).nonzero().squeeze(1)
        # A partial reset rasterises the reset envs only: the env keeps the other envs' last step
        # and drops those rows of a reset's output (zeros here), and training resets a few envs at
        # a time.
        if ids is None:
            layers, maps_true = self._ground_truth(tensordict_reset)
        else:
            maps_true = pose.new_zeros((n, 2) + self.grid.shape)
            if ids.numel():
                layers, maps_true[ids] = self._ground_truth(tensordict_reset, ids)
        if self.source == "true":
            return self._write(tensordict_reset, maps_true, maps_true)
        if ids is None:
            ids = torch.arange(n, device=maps_true.device)
        if ids.numel() > 0:
            self._counter[ids] = 0
            self._fusion.reset(ids)
            frame = self._capture(tensordict_reset, layers, ids)
            self._frames[:, ids] = frame.unsqueeze(0).to(self._frames.dtype)
            self._frame_poses[:, ids] = pose.reshape(-1, 3).index_select(0, ids).unsqueeze(0).to(
                self._frame_poses.dtype)
        maps, map_pose = self._shown()
        return self._write(tensordict_reset, maps, maps_true, map_pose)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        layers, maps_true = self._ground_truth(next_tensordict)
        if self.source == "true":
            return self._write(next_tensordict, maps_true, maps_true)
        if self._counter is None or self._num_envs != maps_true.shape[0]:
            raise RuntimeError("TerrainMaps(source='sensor') must be reset before it is stepped")
        self._counter += 1
        ring = self._frames.shape[0]
        envs = torch.arange(self._num_envs, device=self._counter.device)
        previous = (self._counter - 1) % ring
        held = self._frames[previous, envs]  # advanced indexing: copies
        held_pose = self._frame_poses[previous, envs]
        ids = (self._counter % self.sensor.update_period == 0).nonzero().squeeze(1)
        if ids.numel() > 0:
            rows = MapLayers(*(None if x is None else x.index_select(0, ids) for x in layers))
            held[ids] = self._capture(next_tensordict, rows, ids).to(held.dtype)
            pose = next_tensordict.get(keys.BASE_POSE).reshape(-1, 3).index_select(0, ids)
            held_pose[ids] = pose.to(held_pose.dtype)
        now = self._counter % ring
        self._frames[now, envs] = held
        self._frame_poses[now, envs] = held_pose
        maps, map_pose = self._shown()
        return self._write(next_tensordict, maps, maps_true, map_pose)

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        pose_spec = observation_spec[keys.BASE_POSE]
        shape = pose_spec.shape[:-1] + (2,) + self.grid.shape
        for key in (keys.MAPS, keys.MAPS_TRUE):
            observation_spec[key] = Unbounded(shape=shape, dtype=pose_spec.dtype, device=pose_spec.device)
        if self.map_pose_key:
            observation_spec[self.map_pose_key] = Unbounded(shape=pose_spec.shape, dtype=pose_spec.dtype,
                                                            device=pose_spec.device)
        return observation_spec
