"""Materials from a shape's ``params["material"]`` (bpy 4.5 and 5.0).

``params["material"]`` (written by :func:`datagen.shapes.sampling.sample_material`)::

    base_color       [r, g, b] linear RGB in [0, 1]
    secondary_color  [r, g, b] linear RGB, the second colour of patterned textures (optional:
                     defaults to half the base colour)
    roughness        float in [0, 1]
    texture          "none" | "noise" | "checker" | "wave"
    texture_scale    float, the texture node's Scale on the texture coordinates (optional, 5)
    emission         [r, g, b] linear RGB (optional): an unlit emissive surface of exactly this
                     radiance instead of the BSDF; used by calibration tests, where a pixel must
                     come out as a known value whatever the lights

Every material is a Principled BSDF (metallic 0, no normal/bump input, so the Normal pass stays
the geometric face normal). Patterned textures drive the base colour through a two-stop colour ramp
between ``base_color`` and ``secondary_color`` (Checker uses its own two colour inputs). Texture
coordinates are the object's canonical frame: Object coordinates for objects rendered at the
canonical pose, mapped by ``(p - loc) / scale`` for rooms rendered in metres, so a texture scale
means the same thing for both (and furniture in a room is textured in its own canonical frame).

Node sockets are addressed by index where 4.5 and 5.0 name them differently (5.0 renamed the
"Fac" outputs of texture nodes to "Factor").
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from ..settings import TEXTURES
from .scene import set_use_nodes

PATTERNS = ("noise", "checker", "wave")


def resolve_texture(material: dict[str, Any], override: str = "random") -> str:
    """The texture actually used: ``override`` (``RenderSettings.texture``) unless it is
    ``"random"``, in which case the instance's own ``material["texture"]`` (default "none")."""
    if override not in TEXTURES:
        raise ValueError(f"texture must be one of {TEXTURES}, got {override!r}")
    tex = material.get("texture", "none") if override == "random" else override
    if tex not in ("none", *PATTERNS):
        raise ValueError(f"unknown texture {tex!r} in the material parameters")
    return tex


def _rgba(c: Sequence[float]) -> tuple[float, float, float, float]:
    r, g, b = (float(x) for x in c[:3])
    return (r, g, b, 1.0)


def material_from_params(
    material: dict[str, Any],
    name: str = "ns_material",
    *,
    texture: str = "random",
    texture_space: np.ndarray | None = None,
) -> Any:
    """A new Blender material for ``material`` (the dict described in the module docstring).

    ``texture``: ``RenderSettings.texture`` ("random" keeps the instance's). ``texture_space``:
    a 4x4 similarity (uniform scale, rotation, translation) taking the mesh's object coordinates
    to the canonical frame its texture is defined in (rooms: ``(p - loc) / scale`` for floor and
    walls, the inverse of each piece of furniture's placement for it); None when object
    coordinates are already canonical.
    """
    mat = bpy.data.materials.new(name)
    set_use_nodes(mat)
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.target = "ALL"

    if material.get("emission") is not None:
        emit = nt.nodes.new("ShaderNodeEmission")
        emit.inputs["Color"].default_value = _rgba(material["emission"])
        emit.inputs["Strength"].default_value = 1.0
        nt.links.new(emit.outputs[0], out.inputs["Surface"])
        return mat

    bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
    base = _rgba(material.get("base_color", (0.8, 0.8, 0.8)))
    second = _rgba(material.get("secondary_color", [0.5 * c for c in base[:3]]))
    bsdf.inputs["Base Color"].default_value = base
    bsdf.inputs["Roughness"].default_value = float(material.get("roughness", 0.5))
    bsdf.inputs["Metallic"].default_value = 0.0
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])

    tex = resolve_texture(material, texture)
    if tex == "none":
        return mat

    coords = nt.nodes.new("ShaderNodeTexCoord")
    vector = coords.outputs["Object"]
    if texture_space is not None:
        # Mapping (POINT) computes Rotation(in * Scale) + Location: a similarity s R p + t.
        M = np.asarray(texture_space, dtype=np.float64)
        A = M[:3, :3]
        s = float(np.cbrt(np.linalg.det(A)))
        if s <= 0 or np.abs(A.T @ A - s * s * np.eye(3)).max() > 1e-6 * s * s:
            raise ValueError(
                "texture_space must be a similarity (uniform scale, rotation, translation)"
            )
        mapping = nt.nodes.new("ShaderNodeMapping")
        mapping.vector_type = "POINT"
        mapping.inputs["Scale"].default_value = (s, s, s)
        mapping.inputs["Rotation"].default_value = Matrix((A / s).tolist()).to_euler("XYZ")
        mapping.inputs["Location"].default_value = tuple(float(x) for x in M[:3, 3])
        nt.links.new(vector, mapping.inputs["Vector"])
        vector = mapping.outputs[0]

    scale = float(material.get("texture_scale", 5.0))
    if tex == "checker":
        node = nt.nodes.new("ShaderNodeTexChecker")
        node.inputs["Color1"].default_value = base
        node.inputs["Color2"].default_value = second
        node.inputs["Scale"].default_value = scale
        nt.links.new(vector, node.inputs["Vector"])
        nt.links.new(node.outputs[0], bsdf.inputs["Base Color"])  # outputs[0] = Color
        return mat

    if tex == "noise":
        node = nt.nodes.new("ShaderNodeTexNoise")
        node.noise_dimensions = "3D"
        node.inputs["Detail"].default_value = 4.0
        stops = (0.35, 0.65)  # noise Fac stays near 0.5: stretch its middle to the two colours
    else:  # wave
        node = nt.nodes.new("ShaderNodeTexWave")
        node.wave_type = "BANDS"
        node.inputs["Distortion"].default_value = 2.0
        stops = (0.0, 1.0)
    node.inputs["Scale"].default_value = scale
    nt.links.new(vector, node.inputs["Vector"])
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.interpolation = "LINEAR"
    ramp.color_ramp.elements[0].position = stops[0]
    ramp.color_ramp.elements[0].color = base
    ramp.color_ramp.elements[1].position = stops[1]
    ramp.color_ramp.elements[1].color = second
    # outputs[0] of Noise is "Fac" (4.5) / "Factor" (5.0); of Wave "Color" in both: use Fac/Factor.
    fac = node.outputs[1] if tex == "wave" else node.outputs[0]
    nt.links.new(fac, ramp.inputs[0])
    nt.links.new(ramp.outputs[0], bsdf.inputs["Base Color"])
    return mat
