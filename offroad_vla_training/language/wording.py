"""The refinement's sentences: several templates per slot, picked by a hash of the frame key
(deterministic, never a fixed code), and the surface and light words taken from the caption."""
from __future__ import annotations

import hashlib
import re
from typing import Dict, List, Optional, Sequence

from offroad_vla_training.language.motion import Motion, RefineConfig
from offroad_vla_training.language.refine_obstacles import Obstacle


def pick(key: str, slot: str, options: Sequence[str]) -> str:
    digest = hashlib.blake2b(f'{key}|{slot}'.encode(), digest_size=8).digest()
    return options[int.from_bytes(digest, 'big') % len(options)]


_TURN_ADJ = {'gentle': ('gentle', 'slight', 'mild', 'soft'),
             'moderate': ('moderate', 'clear', 'steady', 'noticeable'),
             'sharp': ('sharp', 'tight', 'hard', 'strong')}
_TURN_ADV = {'gentle': ('gently', 'slightly', 'softly'),
             'moderate': ('steadily', 'clearly', 'moderately'),
             'sharp': ('sharply', 'hard', 'tightly')}
_TURN_MAIN = (
    'the vehicle takes a {adj} {dir} turn',
    'the path curves {adv} to the {dir}',
    'the track bends {adv} to the {dir}',
    'the vehicle follows a {adj} {dir} bend',
    'the line swings {adv} {dir}',
    'the route makes a {adj} {dir} curve',
)
_TURN_LATE = (
    'the path runs straight at first, then curves {adv} to the {dir}',
    'the vehicle keeps straight for a while before a {adj} {dir} turn',
    'after a straight start the track bends {adv} to the {dir}',
)
_TURN_COUNTER = (
    ', then eases back the other way',
    ' before swinging back the other way',
    ', then straightens out again',
)
_STRAIGHT = (
    'the vehicle keeps a straight line',
    'the path runs straight ahead',
    'the track stays straight',
    'the vehicle drives straight on',
)
_STILL = ('the vehicle barely moves', 'the vehicle creeps forward and nearly stops')
# No side or slope words here (``evaluation.directions`` reads those).
_PACE = {
    'slower': ('slow down over the next seconds', 'ease off and slow down',
               'the vehicle slows down'),
    'steady': ('keep a steady speed', 'hold the current speed', 'the speed stays about the same'),
    'faster': ('pick up speed', 'the vehicle speeds up', 'accelerate a little'),
}

_SLOPE_ADV = {'gentle': ('gently', 'slightly', 'mildly'),
              'steady': ('steadily', 'noticeably', 'clearly'),
              'steep': ('steeply', 'sharply', 'strongly')}
_SLOPE_ADJ = {'gentle': ('gentle', 'slight', 'mild'),
              'steady': ('steady', 'noticeable', 'clear'),
              'steep': ('steep', 'strong', 'hard')}
_SLOPE_WHOLE = {
    'up': ('the ground climbs {adv} the whole way', 'it is a {adj} uphill run',
           'the terrain rises {adv} ahead', 'the path goes {adv} uphill'),
    'down': ('the ground descends {adv} the whole way', 'it is a {adj} downhill run',
             'the terrain drops {adv} ahead', 'the path goes {adv} downhill'),
    'flat': ('the ground stays level', 'the terrain is flat', 'the path stays level',
             'the ground is level all along'),
}
_PHASE = {'up': ('climbs', 'goes uphill', 'rises'),
          'down': ('descends', 'goes downhill', 'drops'),
          'flat': ('stays level', 'runs flat')}
_PHASE_LATER_FLAT = ('levels out', 'flattens out', 'becomes level')
_PHASE_LEAD = ('the ground', 'the terrain', 'the path')
_ROUGH = (', over bumpy, uneven ground', ', on a rough and uneven surface',
          ', with a bumpy surface')

_OBSTACLE_NAMES = {2: ('a parked vehicle', 'a stopped car'), 3: ('people', 'pedestrians'),
                   4: ('standing water', 'a patch of water'), 5: ('a bank of snow', 'deep snow'),
                   7: ('rocks', 'a group of rocks')}
_OBSTACLE_SIDE = (
    'keep clear of {what} on the {side}',
    'stay away from {what} on the {side}',
    'give {what} on the {side} some room',
    'mind {what} on the {side}',
)
_OBSTACLE_ON = ('the line goes through {what}, so take it slowly',
                'there is {what} right on the line, to be crossed with care')
_CLEAR = ('nothing blocks the way', 'no obstacle stands in the way', 'the way ahead is clear')

# Surface and light words taken over from the raw caption (never direction or slope words);
# the surface named first in the caption wins, as captions name the road before the background.
_SURFACES = (('snow', 'a snowy track'), ('mud', 'a muddy track'), ('gravel', 'a gravel road'),
             ('sand', 'a sandy track'), ('concrete', 'a concrete road'),
             ('asphalt', 'a paved road'), ('paved', 'a paved road'),
             ('unpaved', 'an unpaved road'),
             ('stony', 'a stony track'), ('earthen', 'an earthen path'), ('dirt', 'a dirt track'),
             ('grass', 'a grassy track'))
_LIGHT = ((r'night', 'at night'), (r'dusk', 'at dusk'), (r'fog', 'in fog'),
          (r'haz[ey]', 'in hazy light'), (r'overcast', 'under an overcast sky'),
          (r'cloud', 'under a cloudy sky'), (r'sunny|sunshine', 'in sunshine'),
          (r'sky is clear|clear sky', 'under a clear sky'), (r'raining|rainy', 'in the rain'))
_SCENE = ('the vehicle drives on {surface}{light}', 'the scene is {surface}{light}',
          'the vehicle is on {surface}{light}')


_SURFACE_RE = re.compile(r'\b(' + '|'.join(word for word, _ in _SURFACES) + ')')
_SURFACE_PHRASE = dict(_SURFACES)
# (substring every match contains, pattern, phrase): the substring test skips most searches.
_LIGHT_RES = tuple((re.match(r'[a-z]+', word).group(0)[:3], re.compile(rf'\b(?:{word})'), phrase)
                   for word, phrase in _LIGHT)
assert all(hint in alternative for hint, pattern, _ in _LIGHT_RES
           for alternative in pattern.pattern[5:-1].split('|')), 'a _LIGHT hint is not in a word'


def scene_sentence(caption: str, key: str) -> Optional[str]:
    text = caption.lower()
    match = _SURFACE_RE.search(text)  # leftmost: captions name the road before the background
    surface = _SURFACE_PHRASE[match.group(1)] if match else None
    light = next((phrase for hint, pattern, phrase in _LIGHT_RES
                  if hint in text and pattern.search(text)), None)
    if surface is None and light is None:
        return None
    surface = surface or 'an off-road track'
    light = ' ' + light if light else ''
    return pick(key, 'scene', _SCENE).format(surface=surface, light=light)


def turn_sentence(motion: Motion, strength: Optional[str], key: str) -> str:
    if motion.turn == 'still':
        return pick(key, 'still', _STILL)
    if motion.turn == 'straight':
        return pick(key, 'straight', _STRAIGHT)
    late = motion.onset > 0.4
    template = pick(key, 'turn', _TURN_LATE if late else _TURN_MAIN)
    text = template.format(**_words(template, key, 't', _TURN_ADJ[strength],
                                    _TURN_ADV[strength]), dir=motion.turn)
    if motion.counter:
        text += pick(key, 'counter', _TURN_COUNTER)
    return text


def _words(template: str, key: str, prefix: str, adjectives: Sequence[str],
           adverbs: Sequence[str]) -> Dict[str, str]:
    """The adjective and adverb a template uses (each slot's pick is independent of the
    others, so skipping an unused one changes no text)."""
    words = {}
    if '{adj}' in template:
        words['adj'] = pick(key, f'{prefix}adj', adjectives)
    if '{adv}' in template:
        words['adv'] = pick(key, f'{prefix}adv', adverbs)
    return words


def slope_sentence(motion: Motion, strength: str, key: str, config: RefineConfig) -> str:
    if len(motion.phases) > 1:
        parts = [pick(key, f'phase{i}', _PHASE_LATER_FLAT if i and c == 'flat' else _PHASE[c])
                 for i, c in enumerate(motion.phases)]
        lead = pick(key, 'lead', _PHASE_LEAD)
        if len(parts) == 2:
            text = f'{lead} {parts[0]} at first, then {parts[1]}'
        else:
            text = f'{lead} {parts[0]} at first, then {parts[1]} and finally {parts[2]}'
    else:
        template = pick(key, 'slope', _SLOPE_WHOLE[motion.slope])
        text = template.format(**_words(template, key, 's', _SLOPE_ADJ[strength],
                                        _SLOPE_ADV[strength]))
    if motion.roughness > config.rough_std:
        text += pick(key, 'rough', _ROUGH)
    return text


def pace_sentence(speed: Optional[str], key: str) -> Optional[str]:
    return None if speed is None else pick(key, 'speed', _PACE[speed])


def obstacle_sentence(obstacles: Optional[List[Obstacle]], key: str) -> Optional[str]:
    if obstacles is None:
        return None
    if not obstacles:
        return pick(key, 'clear', _CLEAR)
    parts = []
    for i, obstacle in enumerate(obstacles[:2]):
        names = _OBSTACLE_NAMES.get(obstacle.label, ('an obstacle',))
        what = pick(key, f'what{i}', names)
        if obstacle.side == 'on':
            parts.append(pick(key, f'on{i}', _OBSTACLE_ON).format(what=what))
        else:
            template = pick(key, f'side{i}', _OBSTACLE_SIDE)
            parts.append(template.format(what=what, side=obstacle.side))
    return '; '.join(parts)


def sentence(text: str) -> str:
    text = text.strip()
    return text[0].upper() + text[1:] + ('' if text.endswith('.') else '.')
