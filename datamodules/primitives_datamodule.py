"""DataModule that simulates the paper's 16 visuo-proprioceptive primitives in MuJoCo and caches them."""

from __future__ import annotations

import json
import logging
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from datamodules.sequence_datamodule import SequenceDataModule
from datamodules.sequences import DataFileError, load_sequences
from datamodules.simulation.primitives import PrimitiveConfig, split_files

log = logging.getLogger(__name__)


def _simulate(config: dict, out_dir: str) -> dict[str, str]:
    """Child-process entry point: simulate, release the GL context, return the paths."""
    from datamodules.simulation.primitives import release_simulator, simulate_dataset

    try:
        return {k: str(v) for k, v in simulate_dataset(PrimitiveConfig(**config), out_dir).items()}
    finally:
        release_simulator()


class PrimitivesDataModule(SequenceDataModule):
    """The 16 MuJoCo hand-waving primitives (training) and the ERS validation and test splits.

    ``prepare_data`` simulates once and caches under ``data_dir/<cache key>/``
    (``train.npz``, ``val_ers.npz``, ``test.npz`` and their JSON sidecars), where the key
    hashes every generator setting and the scene. Changing a setting gives a new cache
    folder; an existing valid cache loads in a fraction of a second. A cache file that
    is missing, unreadable (truncated or corrupt), fails :func:`load_sequences`
    validation, or whose sidecar does not match, is regenerated.

    Three splits. The training file (16 primitives) is also the file of the validation
    loss (the paper validates on its training primitives). ``val_ers.npz`` holds the ERS
    sequences of ``val_seed`` (one draw, or several), the *validation* split on which ERS settings are chosen
    (``callbacks.ERSEvaluation``); ``test.npz`` the draws of ``test_seeds`` (new primitive
    orders, time warps and noise; per-sequence ``draw``), the *test* split that
    ``trainer.test`` scores. The generator settings are those of
    :class:`~datamodules.simulation.primitives.PrimitiveConfig`.

    Args:
        data_dir: Root folder of the caches.
        length: Steps after the home frame (``length + 1`` frames per primitive).
        cycles: Waving cycles of the first arm.
        delay: Steps between the first and the second arm's onset.
        onset: Steps at home before the first arm starts.
        rest: Steps at home at the end.
        ramp: Waving envelope ramp (steps).
        home_angle: Elbow angle of the home posture (degrees).
        amplitude_full: Peak elbow excursion of "full" waving (degrees).
        amplitude_half: Peak elbow excursion of "half" waving (degrees).
        shoulder_angle: Shoulder abduction held throughout (degrees).
        mapping: ``"mirror"`` or ``"anatomical"`` imitation mapping.
        primitives: Subset of primitive names (e.g. for tiny tests); ``None``: all 16.
        image_height: Frame height H.
        image_width: Frame width W.
        control_dt: Seconds per recorded step.
        demo_kp: Demonstrator elbow servo stiffness.
        learner_kp: Learner elbow servo stiffness.
        dampratio: Servo damping relative to critical.
        num_test_sequences: ERS sequences per draw (0: no ERS splits, ``trainer.test`` unavailable).
        test_segments: Primitives per ERS sequence.
        noise_std: Noise on the ERS joints (degrees).
        time_jitter: Time-warp std of the ERS segments (steps).
        val_seed: Seed of the validation draw (order, warps and noise), or a list of seeds for several
            validation draws; ``None``: no validation split.
        test_seeds: Seeds of the test draws, never a ``val_seed`` (``None``: ``[1, 2, 3]``); ``[]``: no test split.
        softmax_units: Softmax units per joint (S).
        batch_size: Sequences per batch; ``None``: all in one batch.
        codec_low: Lowest softmax reference angle (degrees).
        codec_high: Highest softmax reference angle (degrees).
        codec_width: Softmax width (degrees); ``None``: the reference spacing.
        num_workers: DataLoader workers.
        isolate_renderer: Simulate in a spawned child process, so this process never
            holds a GL context and may fork DataLoader workers safely.
    """

    def __init__(
        self,
        data_dir: str = "data",
        length: int = 80,
        cycles: float = 3.0,
        delay: int = 10,
        onset: int = 2,
        rest: int = 8,
        ramp: int = 4,
        home_angle: float = 60.0,
        amplitude_full: float = 50.0,
        amplitude_half: float = 25.0,
        shoulder_angle: float = 85.0,
        mapping: str = "mirror",
        primitives: list[str] | None = None,
        image_height: int = 48,
        image_width: int = 64,
        control_dt: float = 0.05,
        demo_kp: float = 16.0,
        learner_kp: float = 8.0,
        dampratio: float = 1.3,
        num_test_sequences: int = 4,
        test_segments: int = 4,
        noise_std: float = 2.0,
        time_jitter: float = 2.0,
        val_seed: int | list[int] | None = 0,
        test_seeds: list[int] | None = None,
        softmax_units: int = 10,
        batch_size: int | None = None,
        codec_low: float = 0.0,
        codec_high: float = 120.0,
        codec_width: float | None = None,
        num_workers: int = 0,
        isolate_renderer: bool = True,
    ) -> None:
        # the simulator's codec is known: pass its width, so the codes are never fitted
        width = codec_width if codec_width is not None else (codec_high - codec_low) / (softmax_units - 1)
        super().__init__(
            batch_size=batch_size,
            codec_low=codec_low,
            codec_high=codec_high,
            codec_width=width,
            num_workers=num_workers,
        )
        self.config = PrimitiveConfig(
            length=length,
            cycles=cycles,
            delay=delay,
            onset=onset,
            rest=rest,
            ramp=ramp,
            home_angle=home_angle,
            amplitude_full=amplitude_full,
            amplitude_half=amplitude_half,
            shoulder_angle=shoulder_angle,
            mapping=mapping,
            primitives=primitives,
            image_height=image_height,
            image_width=image_width,
            control_dt=control_dt,
            demo_kp=demo_kp,
            learner_kp=learner_kp,
            dampratio=dampratio,
            num_test_sequences=num_test_sequences,
            test_segments=test_segments,
            noise_std=noise_std,
            time_jitter=time_jitter,
            val_seed=val_seed,
            test_seeds=[1, 2, 3] if test_seeds is None else test_seeds,
            codec_low=codec_low,
            codec_high=codec_high,
            codec_units=softmax_units,
            codec_width=codec_width,
        )
        self.data_dir = Path(data_dir)
        self.isolate_renderer = isolate_renderer
        self.simulated = False  # True once this instance has (re)simulated the cache
        self._cache_checked = False

    # ----------------------------------------------------------------- cache
    @property
    def cache_key(self) -> str:
        """Hash of the generator settings (the cache folder's name)."""
        return self.config.cache_key()

    @property
    def cache_dir(self) -> Path:
        """``data_dir/<cache key>``."""
        return self.data_dir / self.cache_key

    @property
    def cache_files(self) -> dict[str, Path]:
        """The cached ``.npz`` files by split: ``train``, and ``val_ers`` / ``test`` where those draws are made."""
        return {s: self.cache_dir / f"{s}.npz" for s in split_files(self.config)}

    def cache_problem(self, validate: bool = True) -> str | None:
        """Why the cache is not usable, or ``None`` if it is.

        Args:
            validate: Also load every file with :func:`load_sequences` (catches
                truncated or corrupt files); otherwise only check that the files exist
                and the sidecars match the settings.
        """
        key = self.cache_key
        for split, path in self.cache_files.items():
            side = path.with_suffix(".json")
            if not path.is_file() or not side.is_file():
                return f"{split} files missing in {self.cache_dir}"
            try:
                meta = json.loads(side.read_text())
            except (OSError, ValueError) as e:
                return f"{side}: unreadable sidecar ({e})"
            if not isinstance(meta, dict) or meta.get("cache_key") != key:
                return f"{side}: sidecar does not match the settings (cache key {key})"
            if validate:
                try:
                    load_sequences(path)
                except DataFileError as e:
                    return str(e)
        return None

    def simulate(self) -> dict[str, Path]:
        """(Re)simulate the data into the cache folder, unconditionally."""
        log.info("simulating primitives into %s", self.cache_dir)
        config, out = self.config.to_dict(), str(self.cache_dir)
        if self.isolate_renderer:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                paths = pool.submit(_simulate, config, out).result()
        else:
            from datamodules.simulation.primitives import simulate_dataset

            paths = simulate_dataset(self.config, out)
        self.simulated = True
        self._cache_checked = True
        return {k: Path(v) for k, v in paths.items()}

    def ensure_cache(self, validate: bool = True) -> dict[str, Path]:
        """Simulate unless a usable cache exists; return the cached file paths.

        Args:
            validate: Load and validate the cached files (see :meth:`cache_problem`).
        """
        problem = self.cache_problem(validate=validate)
        if problem is not None:
            if any(p.exists() for p in self.cache_files.values()):
                log.warning("regenerating the primitives cache: %s", problem)
            self.simulate()
        self._cache_checked = True
        return self.cache_files

    # ----------------------------------------------------------------- hooks
    def prepare_data(self) -> None:
        """Simulate once and cache (validating an existing cache, regenerating a bad one)."""
        self.ensure_cache(validate=True)

    def _paths(self) -> None:
        files = self.cache_files if self._cache_checked else self.ensure_cache(validate=False)
        self.train_path = str(files["train"])
        self.val_path = str(files["train"])
        self.val_ers_path = str(files["val_ers"]) if "val_ers" in files else None
        self.test_path = str(files["test"]) if "test" in files else None
