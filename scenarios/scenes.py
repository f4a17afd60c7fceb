"""The scene table of the synthetic world: every weather/light condition is a row of numbers.

The renderer (``scenarios.world``) has one code path; a scene only changes the parameters below.
Adding a scene is adding a row. The numbers were chosen so each modality wins somewhere (measured
by ``scenarios.stats.contrast_table``): by day RGB sees colour and texture while thermal is near
crossover (warm air, sun-heated ground, objects close to background temperature); at night RGB
loses signal (dark, noisy, only headlights and lamps) while people and engines stay warm against a
cold background; fog attenuates RGB with depth (Koschmieder) and thermal far less.
"""
from __future__ import annotations

import reprlib

from dataclasses import dataclass


@dataclass(frozen=True)
class Scene:
    """Parameters of one condition. Units: light in [0, 1] of full daylight, temperatures in
    degrees C, distances in metres, extinction ``beta`` in 1/m, noise in 8-bit grey levels
    (RGB, gated) or degrees C (thermal)."""

    name: str
    # --- visible light
    ambient: float  # sun/sky light on surfaces
    light_rgb: tuple[float, float, float]  # tint of the ambient light
    sky_rgb: tuple[float, float, float]  # sky radiance at the horizon (0..1)
    sky_top_rgb: tuple[float, float, float]  # sky radiance at the top of the frame
    headlight: float  # ego headlight illumination at 1 m (adds to ambient near the car)
    headlight_range: float  # e-folding distance of the headlight pool
    lamp: float  # brightness of emitters (tail lights, lit windows): on at night/dusk
    glare: float  # bloom around emitters (headlight glare)
    rgb_gain: float  # camera exposure gain (auto-exposure pushes it up in the dark)
    rgb_noise: float  # sensor noise sigma after gain
    # --- atmosphere (Koschmieder: I = J t + A (1 - t), t = exp(-beta d))
    fog_beta: float  # visible-light extinction
    fog_rgb: tuple[float, float, float]  # airlight A
    fog_beta_thermal: float  # long-wave infrared extinction (much weaker than visible)
    fog_beta_nir: float  # near-infrared extinction (gated), between the two
    # --- precipitation: particles as points smeared along the fall direction
    particles: float  # particles per 1000 pixels
    particle_length: float  # streak length as a fraction of image height (0 = flakes)
    particle_rgb: float  # particle brightness in RGB (0..1)
    particle_thermal: float  # particle visibility in thermal (0 = invisible)
    # --- ground
    ground_snow: float  # 0 = bare ground, 1 = fully snow-covered (white, cold)
    wet: float  # wet road: darker, lower thermal contrast
    shadow: float  # darkening of the ground under objects (strong in direct sun, faint if diffuse)
    # --- thermal
    t_air: float  # air temperature
    t_sky: float  # apparent sky temperature (clear sky is very cold)
    solar: float  # solar heating of surfaces, 0 (night) .. 1 (hot sunny day); < 0 = radiative cooling
    thermal_noise: float  # NETD-like noise (degrees C)
    thermal_blur: float  # optics blur sigma as a fraction of image size
    # --- gated (active near-infrared illumination, range gate)
    gated_power: float  # active illumination return at the gate peak
    gated_passive: float  # passive daylight leaking into the gated frame


def _scene(**kw) -> Scene:
    return Scene(**kw)


_CLEAR = dict(fog_beta=0.0, fog_rgb=(0.8, 0.8, 0.8), fog_beta_thermal=0.0, fog_beta_nir=0.0,
              particles=0.0, particle_length=0.0, particle_rgb=0.0, particle_thermal=0.0,
              ground_snow=0.0, wet=0.0, shadow=0.2)

SCENES: dict[str, Scene] = {
    s.name: s
    for s in (
        _scene(name="day", ambient=1.0, light_rgb=(1.0, 0.97, 0.9), sky_rgb=(0.75, 0.85, 0.95),
               sky_top_rgb=(0.35, 0.55, 0.9), headlight=0.0, headlight_range=15.0, lamp=0.0,
               glare=0.0, rgb_gain=0.95, rgb_noise=2.0, **{**_CLEAR, "shadow": 0.6},
               t_air=31.0, t_sky=12.0, solar=0.45, thermal_noise=0.9, thermal_blur=0.012,
               gated_power=0.2, gated_passive=0.6),
        _scene(name="overcast", ambient=0.55, light_rgb=(0.95, 0.97, 1.0),
               sky_rgb=(0.72, 0.74, 0.76), sky_top_rgb=(0.55, 0.57, 0.6), headlight=0.0,
               headlight_range=15.0, lamp=0.1, glare=0.0, rgb_gain=1.2, rgb_noise=4.0,
               **{**_CLEAR, "fog_beta": 0.006, "fog_rgb": (0.62, 0.63, 0.65),
                  "fog_beta_thermal": 0.001, "fog_beta_nir": 0.003, "wet": 0.3},
               t_air=21.0, t_sky=12.0, solar=0.3, thermal_noise=0.6, thermal_blur=0.012,
               gated_power=0.6, gated_passive=0.35),
        _scene(name="dusk", ambient=0.18, light_rgb=(1.0, 0.75, 0.55), sky_rgb=(0.95, 0.55, 0.3),
               sky_top_rgb=(0.25, 0.2, 0.4), headlight=0.5, headlight_range=14.0, lamp=0.6,
               glare=0.25, rgb_gain=2.2, rgb_noise=7.0, **_CLEAR,
               t_air=20.0, t_sky=0.0, solar=0.05, thermal_noise=0.5, thermal_blur=0.012,
               gated_power=0.8, gated_passive=0.1),
        _scene(name="night", ambient=0.012, light_rgb=(0.8, 0.85, 1.0),
               sky_rgb=(0.03, 0.035, 0.06), sky_top_rgb=(0.005, 0.005, 0.015), headlight=0.8,
               headlight_range=9.0, lamp=1.0, glare=0.6, rgb_gain=2.0, rgb_noise=12.0,
               **{**_CLEAR, "shadow": 0.0},
               t_air=9.0, t_sky=-12.0, solar=-0.1, thermal_noise=0.4, thermal_blur=0.012,
               gated_power=1.0, gated_passive=0.0),
        _scene(name="fog", ambient=0.6, light_rgb=(1.0, 1.0, 1.0), sky_rgb=(0.78, 0.78, 0.8),
               sky_top_rgb=(0.74, 0.74, 0.76), headlight=0.1, headlight_range=10.0, lamp=0.3,
               glare=0.2, rgb_gain=1.1, rgb_noise=3.0,
               **{**_CLEAR, "fog_beta": 0.13, "fog_rgb": (0.78, 0.78, 0.8),
                  "fog_beta_thermal": 0.008, "fog_beta_nir": 0.05, "wet": 0.5},
               t_air=7.0, t_sky=6.0, solar=0.0, thermal_noise=0.4, thermal_blur=0.014,
               gated_power=0.9, gated_passive=0.15),
        _scene(name="snow", ambient=0.7, light_rgb=(0.95, 0.97, 1.0), sky_rgb=(0.8, 0.82, 0.85),
               sky_top_rgb=(0.7, 0.72, 0.76), headlight=0.1, headlight_range=12.0, lamp=0.3,
               glare=0.1, rgb_gain=1.0, rgb_noise=4.0,
               **{**_CLEAR, "fog_beta": 0.025, "fog_rgb": (0.82, 0.84, 0.87),
                  "fog_beta_thermal": 0.003, "fog_beta_nir": 0.012, "particles": 14.0,
                  "particle_length": 0.0, "particle_rgb": 0.95, "particle_thermal": 0.4,
                  "ground_snow": 0.85},
               t_air=-3.0, t_sky=-12.0, solar=0.05, thermal_noise=0.5, thermal_blur=0.014,
               gated_power=0.8, gated_passive=0.3),
        _scene(name="rain", ambient=0.45, light_rgb=(0.92, 0.95, 1.0),
               sky_rgb=(0.55, 0.57, 0.6), sky_top_rgb=(0.4, 0.42, 0.46), headlight=0.2,
               headlight_range=12.0, lamp=0.4, glare=0.3, rgb_gain=1.3, rgb_noise=5.0,
               **{**_CLEAR, "fog_beta": 0.02, "fog_rgb": (0.55, 0.57, 0.6),
                  "fog_beta_thermal": 0.004, "fog_beta_nir": 0.01, "particles": 2.5,
                  "particle_length": 0.05, "particle_rgb": 0.75, "particle_thermal": 0.15,
                  "wet": 1.0},
               t_air=12.0, t_sky=9.0, solar=0.0, thermal_noise=0.5, thermal_blur=0.013,
               gated_power=0.8, gated_passive=0.25),
    )
}


def scene_names() -> list[str]:
    """Known scene names, in table order."""
    return list(SCENES)


def get_scene(name: str) -> Scene:
    """The scene called ``name``; an unknown name is a DataError listing the known ones."""
    from scenarios.errors import DataError

    if not isinstance(name, str) or name not in SCENES:
        raise DataError(f"unknown scene {reprlib.repr(name)} (known: {', '.join(SCENES)})")
    return SCENES[name]
