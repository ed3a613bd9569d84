"""VlaPlanner: a Qwen3-VL (+ optional LoRA adapter) that turns one camera image into a Plan.

One forward generation writes the terrain-aware description and then the trajectory
(``reason`` mode), or only the trajectory (``trajectory_only``). The prompt comes from
``prompting.prompt_messages`` through the processor's chat template (``model_io.render_prompt``),
the very text the training records are rendered with. Decoding is greedy, by default constrained
to the token grammar of ``decoding.TrajectoryGrammar`` so the answer always parses, and runs in
the KV-cached jump-forward loop of ``generation.Decoder`` (forced tokens share one forward pass;
static cache and torch.compile are switches of the same loop, ``decoding=``).

Baseline mode (``baseline_demos``): a base VLM without adapter gets three in-context image /
answer demonstrations (``baseline.select_demos``) and its answer is parsed leniently, the way
the paper evaluated base models.
"""
from __future__ import annotations

import math
import os
import time
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

from offroad_vla_planner import answer_format, model_io, pixels
from offroad_vla_planner.plan import Plan
from offroad_vla_planner.prompting import SPEED_PROMPT, check_mode, prompt_messages
from offroad_vla_planner.trajectory import (parse_trajectory, parse_trajectory_lenient,
                                            split_completion)

Demo = Tuple[object, str]


def check_image(image, index: int = 0) -> np.ndarray:
    """Return ``image`` if it is an (H, W, 3) uint8 array, else raise naming what is wrong."""
    if not isinstance(image, np.ndarray):
        raise TypeError(f'image {index} must be a numpy array (H, W, 3) uint8, got '
                        f'{type(image).__name__}')
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f'image {index} must have shape (H, W, 3), got {image.shape}')
    if image.dtype != np.uint8:
        raise ValueError(f'image {index} must be uint8, got {image.dtype}')
    return image


def _to_pil(source, max_pixels: Optional[int]):
    from PIL import Image

    if isinstance(source, (str, os.PathLike)):
        with Image.open(source) as handle:
            image = handle.convert('RGB')
    elif isinstance(source, np.ndarray):
        image = Image.fromarray(np.ascontiguousarray(source)).convert('RGB')
    else:
        image = source.convert('RGB')
    return pixels.fit_pixel_budget(image, max_pixels)


class VlaPlanner:
    """The onboard planner (implements ``plan.Planner``).

    Every setting of the train/serve contract (``answer_format``: mode, num_waypoints, dt,
    decimals, target, max_pixels / min_pixels, and the prompt text) defaults to unset (None)
    and is then taken from the adapter's ``answer_format.json`` (fields it lacks from the
    model folder's), else from ``answer_format.DEFAULTS``. A value given explicitly that
    contradicts the contract raises ``answer_format.ContractMismatch`` naming both values,
    unless ``allow_contract_mismatch`` (then a loud warning).

    Args:
        model: Hugging Face id or local folder of the base model (or an already loaded model;
            then pass ``processor`` too).
        adapter: optional LoRA adapter folder (peft).
        device, dtype: where and in which precision to run ('auto': GPU + bf16 when possible).
        num_waypoints, dt, decimals, mode, target: the trajectory asked for (see above).
            ``mode``: 'reason' (description then trajectory) or 'trajectory_only'.
        max_new_tokens: generation budget; default covers the longest legal answer.
        max_pixels, min_pixels: the image budget: images with more pixels are shrunk (aspect
            kept) before the processor, which resizes into [min_pixels, max_pixels].
        constrained: constrain the trajectory to the grammar (every plan parses).
        baseline_demos: in-context demonstrations ``[(image, answer_text), ...]`` (see
            ``baseline.select_demos``) or a path to SFT records to pick them from; enables
            lenient parsing.
        merge_adapter: fold the adapter into the weights after loading.
        int_digits: magnitude bound of the constrained grammar (|value| < 10 ** int_digits).
        processor: a processor to use instead of loading one.
        trajectory_format: 'text' (digits) or 'compact' (one token per coordinate; its bins
            come from the contract, or ``compact_bins`` for a model without one).
        ego_speed: the prompt holds the vehicle's speed at the image time (an adapter trained
            with it says so in its contract); then every plan needs ``speed=`` (m/s).
        allow_contract_mismatch: accept explicit settings that contradict the contract.
        decoding: ``generation.DecodeOptions`` (or a dict of its fields): jump_forward,
            static_cache, compile. The plans are the same whatever is chosen.

    Raises:
        model_io.ModelNotFoundError: model or adapter not found (the message says how to
            provide it).
        answer_format.ContractMismatch: an explicit setting contradicts the contract.
    """

    def __init__(self, model, adapter: Optional[Union[str, os.PathLike]] = None,
                 device: str = 'auto', dtype='auto', num_waypoints: Optional[int] = None,
                 mode: Optional[str] = None, max_new_tokens: Optional[int] = None,
                 decimals: Optional[int] = None, dt: Optional[float] = None,
                 max_pixels: Optional[int] = None, constrained: bool = True,
                 baseline_demos: Optional[Union[Sequence[Demo], str, os.PathLike]] = None,
                 merge_adapter: bool = False, int_digits: int = 2, processor=None,
                 min_pixels: Optional[int] = None, target: Optional[str] = None,
                 allow_contract_mismatch: bool = False, decoding=None,
                 trajectory_format: Optional[str] = None, compact_bins=None,
                 ego_speed: Optional[bool] = None):
        from offroad_vla_planner import generation

        self.decode_options = generation.DecodeOptions.from_value(decoding)
        self._decoder = None
        self.last_decode: Optional['generation.DecodeResult'] = None
        from offroad_vla_planner import char_grammar, constraint, decoding

        self.contract, self.contract_source = answer_format.find_contract(adapter, model)
        settings = answer_format.resolve(
            self.contract, {'mode': mode, 'num_waypoints': num_waypoints, 'dt': dt,
                            'decimals': decimals, 'target': target,
                            'image_max_pixels': max_pixels, 'image_min_pixels': min_pixels,
                            'trajectory_format': trajectory_format, 'ego_speed': ego_speed},
            source=self.contract_source, allow_mismatch=allow_contract_mismatch)
        self.settings = settings
        self.mode = check_mode(settings['mode'])
        self.num_waypoints = int(settings['num_waypoints'])
        if self.num_waypoints < 1:
            raise ValueError(f'num_waypoints must be >= 1, got {self.num_waypoints}')
        self.decimals = int(settings['decimals'])
        self.dt = float(settings['dt'])
        self.target = settings['target']
        self.max_pixels = int(settings['image_max_pixels'])
        self.min_pixels = (None if settings['image_min_pixels'] is None
                           else int(settings['image_min_pixels']))
        self.constrained = bool(constrained)
        self.ego_speed = bool(settings['ego_speed'])
        self.speed_prompt = (self.contract.speed_prompt if self.contract is not None
                             and self.contract.speed_prompt else SPEED_PROMPT)
        self.trajectory_format = settings['trajectory_format']
        self.compact_bins = None
        if self.trajectory_format == 'compact':
            trained = None if self.contract is None else self.contract.compact_bins
            if trained is not None and compact_bins is not None and trained != compact_bins:
                raise answer_format.ContractMismatch(
                    f'compact_bins={compact_bins} were given, but the model was trained with '
                    f'{trained} ({self.contract_source})')
            self.compact_bins = trained or compact_bins
            if self.compact_bins is None:
                raise ValueError('the compact trajectory format needs its bins from an '
                                 f'adapter contract; {self.contract_source} has none')
        if isinstance(model, (str, os.PathLike)):
            self.model_name = os.fspath(model)
            # Fail on a missing model or adapter before spending time on loading.
            model_io.resolve_model_path(model, 'model')
            if adapter is not None:
                model_io.check_adapter(adapter)
            self.processor = processor or model_io.load_processor(
                model, min_pixels=self.min_pixels, max_pixels=self.max_pixels)
            compact_ids = self._compact_token_ids()
            self.model = model_io.load_model(
                model, dtype=dtype, device=device, adapter=adapter, merge=merge_adapter,
                embedding_rows=None if compact_ids is None else max(compact_ids) + 1)
        else:
            if processor is None:
                raise ValueError('pass processor= together with an already loaded model')
            if adapter is not None:
                raise ValueError('adapter= needs the model as a path or id; apply the adapter '
                                 'to a loaded model yourself (peft.PeftModel.from_pretrained)')
            self.model_name = getattr(getattr(model, 'config', None), '_name_or_path', '')
            self.processor = processor
            compact_ids = self._compact_token_ids()
            if compact_ids is not None:
                model_io.fit_embedding_rows(model, max(compact_ids) + 1)
            self.model = model.eval()
        self.tokenizer = self.processor.tokenizer
        self.device = next(self.model.parameters()).device
        self.adapter = None if adapter is None else os.fspath(adapter)

        self.demos: List[Demo] = []
        if baseline_demos is not None:
            from offroad_vla_planner.baseline import demos_for_prompt, load_demos

            if self.compact_bins is not None:
                raise ValueError('in-context demos are written in the text format; they '
                                 'cannot be used with the compact trajectory format')

            if isinstance(baseline_demos, (str, os.PathLike)):
                baseline_demos = load_demos(baseline_demos, num_waypoints=self.num_waypoints,
                                            decimals=self.decimals)
            self.demos = demos_for_prompt(baseline_demos, self.mode, self.decimals)
        self.baseline = bool(self.demos)
        self._demo_images = [_to_pil(img, self.max_pixels) for img, _ in self.demos]

        self.grammar_config = char_grammar.GrammarConfig(
            num_waypoints=self.num_waypoints, decimals=self.decimals, int_digits=int_digits,
            compact_ids=compact_ids)
        if max_new_tokens is None:
            max_new_tokens = (char_grammar.reason_token_budget(self.grammar_config)
                              if self.mode == 'reason'
                              else char_grammar.trajectory_only_token_budget(
                                  self.grammar_config))
        self.max_new_tokens = int(max_new_tokens)
        self.grammar = (decoding.grammar_for(self.tokenizer, self.grammar_config)
                        if self.constrained else None)
        if self.grammar is not None:
            # Fails early (ValueError) when the budget cannot fit a whole trajectory.
            constraint.check_budget(self.grammar, self.mode, self.max_new_tokens)
        self.prompt_text = model_io.render_prompt(self.processor, self.messages())

    def _compact_token_ids(self) -> Optional[tuple]:
        """The compact format's token ids in this planner's tokenizer (added if it lacks
        them), checked against the ids the adapter was trained with; None for text."""
        if self.compact_bins is None:
            return None
        ids = model_io.add_compact_tokens(self.processor.tokenizer, self.compact_bins)
        trained = None if self.contract is None else self.contract.compact_token_ids
        if trained is not None and tuple(trained) != ids:
            raise answer_format.ContractMismatch(
                f'the compact tokens have ids {ids[0]}..{ids[-1]} in this tokenizer but '
                f'{trained[0]}..{trained[-1]} in training ({self.contract_source}); use the '
                'base model the adapter was trained on')
        return ids

    # ----- prompt -----

    def messages(self, speed: Optional[float] = None) -> List[dict]:
        """The chat messages of one query (demos first in baseline mode); ``speed`` (m/s)
        for a planner with ``ego_speed``.

        With the contract's own settings, its saved prompt texts are used verbatim: the text
        the adapter was trained on, even if this version would word the prompt differently.
        """
        system = instruction = None
        contract = self.contract
        if contract is not None and contract.plans and all(
                self.settings[k] == getattr(contract, k)
                for k in ('mode', 'num_waypoints', 'decimals')) and math.isclose(
                    self.dt, contract.dt or self.dt) and (
                        contract.trajectory_format or 'text') == self.trajectory_format:
            system, instruction = contract.system_prompt, contract.user_prompt
        return prompt_messages(self.mode, self.num_waypoints, self.dt, self.decimals,
                               demos=self.demos or None, system=system,
                               instruction=instruction,
                               trajectory_format=self.trajectory_format, speed=speed,
                               speed_prompt=self.speed_prompt)

    def check_speeds(self, speeds: Optional[Sequence[float]], count: int
                     ) -> Optional[List[float]]:
        """``speeds`` as floats, one per image, if and only if this planner takes them."""
        if not self.ego_speed:
            if speeds is not None:
                raise ValueError('speeds were given, but this planner has no speed in its '
                                 f'prompt (ego_speed is off; {self.contract_source})')
            return None
        if speeds is None:
            raise ValueError('this planner was trained with the vehicle speed in its prompt '
                             f'(ego_speed, {self.contract_source}): pass speed= in m/s')
        if len(speeds) != count:
            raise ValueError(f'{len(speeds)} speeds for {count} images')
        return [float(v) for v in speeds]

    def model_inputs(self, images: Sequence[np.ndarray],
                     descriptions: Optional[Sequence[str]] = None,
                     speeds: Optional[Sequence[float]] = None):
        """The processor's batch for these images (left-padded), as ``plan_batch`` feeds it
        to the model: the images at the contract's budget, the prompt of ``messages``, and
        each row's forced description after it when ``descriptions`` are given, with the
        newline that ends a description (so the tokenizer writes its end as in training,
        e.g. ``.\n``; the marker follows). ``speeds``: each row's speed (``ego_speed``)."""
        images = [check_image(img, i) for i, img in enumerate(images)]
        speeds = self.check_speeds(speeds, len(images))
        pil = [_to_pil(img, self.max_pixels) for img in images]
        per_row = [self._demo_images + [img] for img in pil]
        texts = [self.prompt_text] * len(images)
        if speeds is not None:
            texts = [model_io.render_prompt(self.processor, self.messages(speed=v))
                     for v in speeds]
        if descriptions is not None:
            if len(descriptions) != len(images):
                raise ValueError(f'{len(descriptions)} descriptions for {len(images)} images')
            texts = [text + ' '.join(d.split()) + '\n' for text, d in zip(texts, descriptions)]
        self.tokenizer.padding_side = 'left'
        return self.processor(text=texts, images=per_row if self.demos else pil, padding=True,
                              return_tensors='pt')

    def _logits_processor(self, after_description: bool = False):
        """The step-by-step HF ``generate`` equivalent of this planner's constraint (the
        reference the decode loop is tested against)."""
        from offroad_vla_planner.constraint import TrajectoryLogitsProcessor

        return TrajectoryLogitsProcessor(self.grammar, mode=self.mode,
                                         max_new_tokens=self.max_new_tokens,
                                         after_description=after_description)

    def constraint(self, batch: int, after_description: bool = False):
        """The per-row constraint of one batch: the grammar's, or none when unconstrained."""
        from offroad_vla_planner.constraint import TrajectoryConstraint
        from offroad_vla_planner.generation import FreeConstraint

        if self.grammar is None:
            return FreeConstraint(batch)
        return TrajectoryConstraint(self.grammar, batch, mode=self.mode,
                                    max_new_tokens=self.max_new_tokens,
                                    after_description=after_description)

    @property
    def decoder(self):
        """The decode loop (kept: it holds the static cache and the compiled step)."""
        from offroad_vla_planner.generation import Decoder

        if self._decoder is None or self._decoder.options != self.decode_options:
            self._decoder = Decoder(self.model, self.decode_options)
        return self._decoder

    def eos_token_ids(self) -> List[int]:
        eos = self.model.generation_config.eos_token_id
        eos = set(eos if isinstance(eos, (list, tuple)) else [eos]) - {None}
        eos.add(self.tokenizer.eos_token_id)
        return sorted(eos)

    # ----- planning -----

    def plan(self, image_rgb: np.ndarray, speed: Optional[float] = None) -> Plan:
        """Plan from one RGB image (H, W, 3) uint8; ``speed``: the vehicle's speed (m/s)
        at the image time, for a planner with ``ego_speed`` (and only then)."""
        return self.plan_batch([image_rgb], speeds=None if speed is None else [speed])[0]

    def plan_batch(self, images: Sequence[np.ndarray],
                   descriptions: Optional[Sequence[str]] = None,
                   speeds: Optional[Sequence[float]] = None) -> List[Plan]:
        """Plan for several images in one batched, left-padded decode.

        ``descriptions`` (reason mode, constrained): teacher-forced descriptions, one per
        image (e.g. the ground truth's refined language); the model then writes only the
        trajectory after each, so language and trajectory decoding can be told apart.
        ``speeds``: each image's vehicle speed (m/s), for a planner with ``ego_speed``.
        Timings of each plan are the batch's, divided evenly over its plans: ``preprocess_s``
        (images and prompt), ``vision_s`` (vision tower), ``prefill_s`` (prompt pass),
        ``decode_s`` (the decode loop), ``generate_s`` (vision + prefill + decode),
        ``parse_s`` and ``total_s``. ``last_decode`` keeps the batch's ``DecodeResult``
        (forward passes, forced tokens).
        """
        if not images:
            return []
        forced = descriptions is not None
        if forced and (self.mode != 'reason' or self.grammar is None or self.baseline):
            raise ValueError('forced descriptions need reason mode with constrained decoding '
                             'and no in-context demos')
        t0 = time.perf_counter()
        inputs = self.model_inputs(images, descriptions, speeds).to(self.device)
        if 'pixel_values' in inputs:
            inputs['pixel_values'] = inputs['pixel_values'].to(self.model.dtype)
        t1 = time.perf_counter()
        result = self.decoder.generate(inputs, self.constraint(len(images), forced),
                                       self.max_new_tokens, self.eos_token_ids(),
                                       self.tokenizer.pad_token_id)
        t2 = time.perf_counter()
        self.last_decode = result
        texts = self.tokenizer.batch_decode(result.tokens, skip_special_tokens=True,
                                            clean_up_tokenization_spaces=False)
        if forced:
            texts = [' '.join(d.split()) + '\n' + text for d, text in zip(descriptions, texts)]
        plans = [self._parse(text, len(tokens)) for text, tokens in zip(texts, result.tokens)]
        t3 = time.perf_counter()
        n = len(plans)
        phases = result.timings
        for plan in plans:
            plan.timings = {'preprocess_s': (t1 - t0) / n, 'vision_s': phases['vision_s'] / n,
                            'prefill_s': phases['prefill_s'] / n,
                            'decode_s': phases['decode_s'] / n, 'generate_s': (t2 - t1) / n,
                            'parse_s': (t3 - t2) / n, 'total_s': (t3 - t0) / n}
        return plans

    def _parse(self, text: str, count: int) -> Plan:
        description, body = split_completion(text)
        if self.baseline:
            points = parse_trajectory_lenient(text)
            error = None
            if points is None:
                error = 'no trajectory found in the answer'
            elif len(points) < self.num_waypoints:
                error = f'{len(points)} waypoints, expected {self.num_waypoints}'
                points = None
            else:
                # Extra points (a longer horizon) are cut; the time index stays aligned.
                points = points[:self.num_waypoints]
            if body is None and points is not None:
                description = ''
            return Plan(description=description, waypoints=points, raw_text=text,
                        num_generated_tokens=count, error=error)
        try:
            if self.compact_bins is not None:
                if body is None:
                    raise ValueError('no <trajectory> marker in the answer')
                points = self.compact_bins.parse(body, self.num_waypoints)
            else:
                points = parse_trajectory(text, num_waypoints=self.num_waypoints)
        except ValueError as exc:
            return Plan(description=description, waypoints=None, raw_text=text,
                        num_generated_tokens=count, error=str(exc))
        return Plan(description=description, waypoints=points, raw_text=text,
                    num_generated_tokens=count)

    def __repr__(self) -> str:
        return (f'VlaPlanner(model={self.model_name!r}, adapter={self.adapter!r}, '
                f'mode={self.mode!r}, num_waypoints={self.num_waypoints}, '
                f'constrained={self.constrained}, baseline={self.baseline}, '
                f'device={str(self.device)!r})')
