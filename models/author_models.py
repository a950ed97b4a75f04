"""Generates the meshes, textures and templated SDF files of novaplan_models.

Run it from anywhere with the project's interpreter:

    .venv/bin/python models/author_models.py

It writes, next to this file:

* `fr3/meshes/fr3_link{0..7}.obj` + `fr3/meshes/fr3.mtl`: visual shells of the
  Franka FR3 (white capsule-like links and housings, dark grey joint caps),
  built in each link's frame from the kinematics of hardware.md section 1 and
  sized after the collision capsules of hardware.md section 3.
* `scene/meshes/table_top.{obj,mtl,png}`: the table top with a wood texture.
* `scene/meshes/block_<colour>.{obj,mtl,png}`: UV-mapped 2-inch cubes whose
  textures are the saturated block colour with a high-contrast speckle of the
  same hue (different on every face), so that an HSV segmenter finds the block
  and a Lucas-Kanade point tracker finds corners on it.
* `scene/block_<colour>.sdf` and `scene/bin_<colour>.sdf`: the block and bin
  models, from one template each so that the variants cannot drift apart.
* The task models (issue 7; see "Task models" below for their geometry and
  contact design): `scene/slot_yellow.sdf` (the low-tolerance sorting
  slot), `scene/cabinet.sdf` + `scene/drawer_{left,right}.sdf` (search and
  drawer opening), `scene/board_red.sdf` + `scene/peg_{yellow,blue,green}.sdf`
  (assembly), `scene/box_purple.sdf` (block insertion), `scene/mug_red.sdf`
  + `scene/rack_blue.sdf`, `scene/cup_green.sdf` + `scene/saucer_yellow.sdf`,
  `scene/can_blue.sdf` + `scene/plant.sdf`, and the textured meshes of the
  pegs, mug, cup, can and drawer fronts (`scene/meshes/<name>.{obj,mtl,png}`,
  speckled like the blocks for the point tracker).

Everything is deterministic: numbers are written with fixed precision, random
patterns come from generators seeded by name, and PNGs are written without
time stamps, so running the script twice gives identical bytes.
"""

import colorsys
import dataclasses as dc
import hashlib
import io
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
import trimesh

MODELS_DIR = Path(__file__).resolve().parent

# --------------------------------------------------------------------------
# Mesh building
# --------------------------------------------------------------------------


def _rotation_z_to(direction):
    """Rotation matrix taking +z onto the unit vector `direction`."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(z, d)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _rotation_rpy(roll, pitch, yaw):
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


class MeshBuilder:
    """Triangles grouped by material, with per-vertex normals and UVs."""

    def __init__(self):
        # material name -> list of (vertices, normals, uvs or None, faces)
        self.parts = {}

    def add(self, material, vertices, normals, faces, uvs=None):
        self.parts.setdefault(material, []).append(
            (
                np.asarray(vertices, float),
                np.asarray(normals, float),
                None if uvs is None else np.asarray(uvs, float),
                np.asarray(faces, int),
            )
        )

    def _add_local(self, material, v, n, f, R, p, uvs=None):
        """Adds a part given in a local frame posed by (R, p)."""
        v = np.asarray(v) @ R.T + p
        n = np.asarray(n) @ R.T
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        self.add(material, v, n, f, uvs)

    def cylinder(self, material, p0, p1, radius, radius1=None, segments=40,
                 caps=True):
        """A cylinder (or frustum when radius1 is given) from p0 to p1."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        length = float(np.linalg.norm(p1 - p0))
        r0 = radius
        r1 = radius if radius1 is None else radius1
        t = 2 * np.pi * np.arange(segments) / segments
        c, s = np.cos(t), np.sin(t)
        # The side normal tilts when the radius changes along the axis.
        slope = (r0 - r1) / length
        side_n = np.stack([c, s, np.full_like(c, slope)], 1)
        v = np.concatenate(
            [np.stack([r0 * c, r0 * s, np.zeros_like(c)], 1),
             np.stack([r1 * c, r1 * s, np.full_like(c, length)], 1)])
        n = np.concatenate([side_n, side_n])
        f = []
        for i in range(segments):
            j = (i + 1) % segments
            f += [[i, j, segments + j], [i, segments + j, segments + i]]
        if caps:
            base = len(v)
            for z, r, sign in ((0.0, r0, -1.0), (length, r1, 1.0)):
                ring = np.stack([r * c, r * s, np.full_like(c, z)], 1)
                centre = np.array([[0.0, 0.0, z]])
                v = np.concatenate([v, centre, ring])
                n = np.concatenate(
                    [n, np.tile([0.0, 0.0, sign], (segments + 1, 1))])
                for i in range(segments):
                    j = (i + 1) % segments
                    a, b = base + 1 + i, base + 1 + j
                    f.append([base, b, a] if sign < 0 else [base, a, b])
                base += segments + 1
        self._add_local(material, v, n, f, _rotation_z_to(p1 - p0), p0)

    def capsule(self, material, p0, p1, radius, segments=40, rings=8):
        """A sphere-swept segment from p0 to p1 (a sphere when p0 == p1)."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        axis = p1 - p0
        length = float(np.linalg.norm(axis))
        R = _rotation_z_to(axis) if length > 0 else np.eye(3)
        t = 2 * np.pi * np.arange(segments) / segments
        # Latitudes: south pole .. equator (at z=0), equator .. north pole
        # (at z=length).
        lat_s = np.linspace(-np.pi / 2, 0, rings + 1)
        lat_n = np.linspace(0, np.pi / 2, rings + 1)
        rows = [(a, 0.0) for a in lat_s] + [(a, length) for a in lat_n]
        v, n = [], []
        for lat, z0 in rows:
            cl, sl = np.cos(lat), np.sin(lat)
            for tt in t:
                normal = [cl * np.cos(tt), cl * np.sin(tt), sl]
                n.append(normal)
                v.append([radius * normal[0], radius * normal[1],
                          z0 + radius * normal[2]])
        f = []
        for r in range(len(rows) - 1):
            for i in range(segments):
                j = (i + 1) % segments
                a, b = r * segments + i, r * segments + j
                c_, d = a + segments, b + segments
                f += [[a, b, d], [a, d, c_]]
        self._add_local(material, np.array(v), np.array(n), f, R, p0)

    def box(self, material, centre, size, R=None, uv_rects=None):
        """A box; uv_rects optionally maps each face (+x,-x,+y,-y,+z,-z) to
        a (u0, v0, u1, v1) rectangle of the texture."""
        R = np.eye(3) if R is None else R
        h = np.asarray(size, float) / 2
        v, n, uv, f = [], [], [], []
        # For each face: outward normal, and two in-plane axes (u, v) chosen
        # so that (u, v, normal) is right-handed and the texture reads
        # upright when looking at the face from outside.
        faces = [
            ([1, 0, 0], [0, 1, 0], [0, 0, 1]),
            ([-1, 0, 0], [0, -1, 0], [0, 0, 1]),
            ([0, 1, 0], [-1, 0, 0], [0, 0, 1]),
            ([0, -1, 0], [1, 0, 0], [0, 0, 1]),
            ([0, 0, 1], [1, 0, 0], [0, 1, 0]),
            ([0, 0, -1], [1, 0, 0], [0, -1, 0]),
        ]
        for k, (nn, uu, vv) in enumerate(faces):
            nn, uu, vv = (np.array(a, float) for a in (nn, uu, vv))
            base = len(v)
            for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                v.append(h * (nn + su * uu + sv * vv))
                n.append(nn)
                if uv_rects is not None:
                    u0, v0, u1, v1 = uv_rects[k]
                    uv.append([u0 if su < 0 else u1, v0 if sv < 0 else v1])
            f += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
        self._add_local(material, v, n, f, R, np.asarray(centre, float),
                        uvs=uv if uv_rects is not None else None)

    def to_trimesh(self):
        """All parts as one trimesh (for checks: bounds, face counts)."""
        meshes = [trimesh.Trimesh(v, f, process=False)
                  for parts in self.parts.values() for v, _, _, f in parts]
        return trimesh.util.concatenate(meshes)

    def obj_text(self, mtllib, object_name):
        """Wavefront OBJ text with one `usemtl` group per material."""
        out = io.StringIO()
        out.write("# Generated by models/author_models.py; do not edit.\n")
        out.write(f"mtllib {mtllib}\no {object_name}\n")
        offset = 0
        uv_offset = 0
        for material in sorted(self.parts):
            for v, n, uv, f in self.parts[material]:
                for x in v:
                    out.write(f"v {x[0]:.6f} {x[1]:.6f} {x[2]:.6f}\n")
                for x in n:
                    out.write(f"vn {x[0]:.5f} {x[1]:.5f} {x[2]:.5f}\n")
                if uv is not None:
                    for x in uv:
                        out.write(f"vt {x[0]:.6f} {x[1]:.6f}\n")
                out.write(f"usemtl {material}\n")
                for tri in f:
                    ids = tri + 1 + offset
                    if uv is not None:
                        tids = tri + 1 + uv_offset
                        out.write("f " + " ".join(
                            f"{a}/{b}/{a}" for a, b in zip(ids, tids)) + "\n")
                    else:
                        out.write("f " + " ".join(
                            f"{a}//{a}" for a in ids) + "\n")
                offset += len(v)
                if uv is not None:
                    uv_offset += len(uv)
        return out.getvalue()


def mtl_text(materials):
    """MTL text; `materials` maps name -> (rgb, texture file name or None)."""
    out = io.StringIO()
    out.write("# Generated by models/author_models.py; do not edit.\n")
    for name in sorted(materials):
        rgb, texture = materials[name]
        out.write(f"newmtl {name}\n")
        out.write("Ka {:.4f} {:.4f} {:.4f}\n".format(*rgb))
        out.write("Kd {:.4f} {:.4f} {:.4f}\n".format(*rgb))
        out.write("Ks 0.1500 0.1500 0.1500\nNs 30.0000\nd 1.0000\nillum 2\n")
        if texture:
            out.write(f"map_Kd {texture}\n")
    return out.getvalue()


def png_bytes(image):
    """PNG bytes without time stamps or other varying chunks."""
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=False, compress_level=9)
    return buffer.getvalue()


def _rng(name):
    """A generator seeded from a name, identical on every run."""
    seed = int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")
    return np.random.default_rng(seed)


# --------------------------------------------------------------------------
# Franka FR3 visual shells
# --------------------------------------------------------------------------

# Link offsets of hardware.md section 1 (franka_description kinematics.yaml).
D1, D3, A4, D5, A7, D_FLANGE = 0.333, 0.316, 0.0825, 0.384, 0.088, 0.107

FR3_WHITE = (0.93, 0.93, 0.92)  # FR3 link shells: white / light grey.
FR3_DARK = (0.22, 0.22, 0.24)  # Joint caps, rings and the flange.
FR3_MATERIALS = {"fr3_white": (FR3_WHITE, None),
                 "fr3_dark": (FR3_DARK, None)}


def _housing(m, centre, axis, radius, half_length, cap=0.004):
    """A joint housing: a white cylinder about the joint axis with dark caps.

    The housing is symmetric about its joint axis, so it looks the same
    whichever of the two links it is attached to.
    """
    c, a = np.asarray(centre, float), np.asarray(axis, float)
    m.cylinder("fr3_white", c - half_length * a, c + half_length * a, radius)
    for sign in (-1.0, 1.0):
        end = c + sign * half_length * a
        m.cylinder("fr3_dark", end, end + sign * cap * a, 0.8 * radius)


def _ring(m, centre, axis, radius, width=0.008):
    """A dark seam ring around a roll joint."""
    c, a = np.asarray(centre, float), np.asarray(axis, float)
    m.cylinder("fr3_dark", c - a * width / 2, c + a * width / 2, radius)


def fr3_link_meshes():
    """Visual shells per link, each in its own link frame (URDF frames).

    Sizes follow the franka_description collision capsules (hardware.md
    section 3, radii 0.06/0.05/0.04); the shapes add the tubes between the
    joint housings so the arm reads as one continuous, rounded body.
    """
    links = {}
    x, y, z = np.eye(3)

    # link0: the base. Base plate on the mounting surface (z = 0), the lower
    # part of the joint-1 column up to the seam at z 0.14, and the cable
    # connector block behind it (the L0 capsule at x -0.075, axis x).
    m = MeshBuilder()
    m.box("fr3_dark", [-0.045, 0, 0.0075], [0.25, 0.19, 0.015])
    m.cylinder("fr3_white", [0, 0, 0.015], [0, 0, 0.14], 0.062)
    m.capsule("fr3_white", [-0.125, 0, 0.065], [-0.04, 0, 0.065], 0.05)
    _ring(m, [0, 0, 0.14], z, 0.064)
    links[0] = m

    # link1 (origin at joint 2, i.e. 0.333 above the base; joint 1 axis z):
    # the column from the seam down at z -0.193 (world z 0.14) to the top,
    # rounded where it meets the joint-2 housing (carried by link2).
    m = MeshBuilder()
    m.cylinder("fr3_white", [0, 0, -(D1 - 0.14)], [0, 0, -0.02], 0.06)
    m.capsule("fr3_white", [0, 0, -0.02], [0, 0, -0.02], 0.06)
    links[1] = m

    # link2: joint-2 housing about its own z axis; the upper arm leaves along
    # -y (joint 3 sits at y = -0.316) up to a seam ring at y = -0.12.
    m = MeshBuilder()
    _housing(m, [0, 0, 0], z, 0.062, 0.06)
    m.cylinder("fr3_white", [0, 0, 0], [0, -0.12, 0], 0.06, caps=False)
    _ring(m, [0, -0.12, 0], y, 0.062)
    links[2] = m

    # link3 (origin at joint 3, z along the upper arm, away from joint 2):
    # the rest of the upper arm from the seam (z -0.196) and the elbow stub
    # out to joint 4 at x = +0.0825.
    m = MeshBuilder()
    m.cylinder("fr3_white", [0, 0, -(D3 - 0.12)], [0, 0, 0], 0.06)
    m.capsule("fr3_white", [0, 0, 0], [A4, 0, 0], 0.058)
    links[3] = m

    # link4: the elbow (joint-4 housing about z), the stub back to the
    # forearm axis at x = -0.0825, and the forearm root along +y up to the
    # joint-5 seam ring at y 0.07.
    m = MeshBuilder()
    _housing(m, [0, 0, 0], z, 0.062, 0.06)
    m.capsule("fr3_white", [0, 0, 0], [-A4, 0, 0], 0.058)
    m.cylinder("fr3_white", [-A4, 0, 0], [-A4, 0.07, 0], 0.06)
    _ring(m, [-A4, 0.07, 0], y, 0.062)
    links[4] = m

    # link5 (origin at the wrist, joint 5 and 6 axes crossing; z points from
    # the elbow to the wrist, so the forearm spans z -0.314 .. 0): a thick
    # root (L5 capsule r 0.06 at z -0.26), tapering to the wrist, plus the
    # slender rib of the second L5 capsule (r 0.025 at y 0.08).
    m = MeshBuilder()
    z_root = -(D5 - 0.07)
    m.cylinder("fr3_white", [0, 0, z_root], [0, 0, -0.21], 0.06)
    m.cylinder("fr3_white", [0, 0, -0.21], [0, 0, -0.03], 0.06,
               radius1=0.045)
    m.capsule("fr3_white", [0, 0.08, -0.2], [0, 0.08, -0.06], 0.025)
    m.capsule("fr3_white", [0, 0.05, -0.2], [0, 0.05, -0.06], 0.03)
    links[5] = m

    # link6 (origin at the wrist, z = joint 6 axis = -y of link5): the wrist
    # housing (L6 capsule r 0.05 centred at z -0.03) and the arm out to
    # joint 7 at x = +0.088.
    m = MeshBuilder()
    _housing(m, [0, 0, -0.025], z, 0.052, 0.07)
    m.capsule("fr3_white", [0, 0, 0], [A7, 0, 0], 0.045)
    links[6] = m

    # link7 (origin at joint 7, z = joint 7 axis, flange face at z 0.107):
    # the roll body (L7 capsule r 0.04), the pilot block of the second L7
    # capsule in the frame yawed +pi/4, the dark seam ring and flange.
    m = MeshBuilder()
    m.cylinder("fr3_white", [0, 0, -0.05], [0, 0, 0.09], 0.042)
    m.capsule("fr3_white", [0, 0, -0.05], [0, 0, -0.05], 0.042)
    R_yaw = _rotation_rpy(0, 0, np.pi / 4)
    m.box("fr3_white", R_yaw @ [0.045, 0, 0.078], [0.055, 0.05, 0.05],
          R=R_yaw)
    m.capsule("fr3_white", R_yaw @ [0.055, 0, 0.078],
              R_yaw @ [0.065, 0, 0.078], 0.027)
    _ring(m, [0, 0, 0.09], z, 0.044)
    m.cylinder("fr3_dark", [0, 0, 0.094], [0, 0, D_FLANGE], 0.0315)
    links[7] = m
    return links


# --------------------------------------------------------------------------
# Table
# --------------------------------------------------------------------------

TABLE_SIZE = (1.4, 1.0, 0.04)  # Top, x by y by thickness (metres).


def wood_texture(width=512, height=384, name="table_top"):
    """A light-oak texture: grain lines along u, with knots and streaks."""
    rng = _rng(name)
    # Low-frequency noise (bicubic upsampling of a coarse grid) warps the grain.
    noise = rng.standard_normal((height // 24, width // 128))
    warp = np.asarray(
        Image.fromarray(noise.astype(np.float32))
        .resize((width, height), Image.BICUBIC))
    vv, uu = np.mgrid[0:height, 0:width].astype(float)
    grain = np.sin(2 * np.pi * (vv / 11.0 + 0.7 * warp + 0.002 * uu))
    fine = rng.standard_normal((height, width // 4)).repeat(4, axis=1)
    shade = 0.80 + 0.10 * grain + 0.03 * fine
    for _ in range(5):  # knots
        cu, cv = rng.uniform(0, width), rng.uniform(0, height)
        d2 = ((uu - cu) / 14.0) ** 2 + ((vv - cv) / 6.0) ** 2
        shade -= 0.18 * np.exp(-d2)
    oak = np.array([196.0, 150.0, 102.0])
    rgb = np.clip(shade[..., None] * oak, 0, 255).astype(np.uint8)
    return Image.fromarray(rgb)


def table_top_mesh():
    """The table top box (top face at z = 0) with the texture on all faces."""
    m = MeshBuilder()
    lx, ly, lz = TABLE_SIZE
    grain = (0.0, 0.0, 1.0, 1.0)
    edge = (0.0, 0.0, 1.0, 0.05)  # a thin strip of the same grain
    m.box("table_wood", [0, 0, -lz / 2], [lx, ly, lz],
          uv_rects=[edge, edge, edge, edge, grain, grain])
    return m


# --------------------------------------------------------------------------
# Blocks and bins
# --------------------------------------------------------------------------

BLOCK_SIZE = 0.0508  # 2-inch cube (tasks.md section 2).
BLOCK_MASS = 0.08  # kg, a 2-inch wooden cube (~600 kg/m^3).
BLOCK_TILE = 256  # texture pixels per face
# Colour name -> hue in degrees (OpenCV hue = degrees / 2). The hues sit in the
# middle of their colour classes so that the light/dark speckle (which keeps
# the hue) never leaves the class.
BLOCK_HUES = {
    "red": 0.0,
    "orange": 28.0,
    "yellow": 54.0,
    "green": 125.0,
    "blue": 222.0,
    "purple": 282.0,
}
# Value range of the speckle per colour: dark yellow turns olive, so yellow
# keeps brighter darks.
_VALUE_RANGE = {"yellow": (0.55, 1.0), "orange": (0.5, 1.0)}


def _hsv_to_rgb255(h_deg, s, v):
    r, g, b = colorsys.hsv_to_rgb((h_deg % 360.0) / 360.0, s, v)
    return (int(round(r * 255)), int(round(g * 255)), int(round(b * 255)))


def block_face_tile(colour, face):
    """One 256x256 face: saturated base colour with a same-hue speckle of
    rectangles, rotated squares and dots, seeded per colour and face."""
    hue = BLOCK_HUES[colour]
    v_lo, v_hi = _VALUE_RANGE.get(colour, (0.42, 1.0))
    rng = _rng(f"block_{colour}_face{face}")
    image = Image.new("RGB", (BLOCK_TILE, BLOCK_TILE),
                      _hsv_to_rgb255(hue, 0.92, 0.82))
    draw = ImageDraw.Draw(image)
    for k in range(110):
        # Alternate dark and light marks for contrast in both directions.
        if k % 2 == 0:
            value = rng.uniform(v_lo, v_lo + 0.15)
        else:
            value = rng.uniform(v_hi - 0.05, v_hi)
        fill = _hsv_to_rgb255(hue, rng.uniform(0.75, 1.0), value)
        cx, cy = rng.uniform(0, BLOCK_TILE, 2)
        size = rng.uniform(6, 26)
        kind = rng.integers(3)
        if kind == 0:
            w, h = size, rng.uniform(0.4, 1.0) * size
            draw.rectangle([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2],
                           fill=fill)
        elif kind == 1:
            a = rng.uniform(0, np.pi / 2)
            pts = [(cx + size / 2 * np.cos(a + j * np.pi / 2),
                    cy + size / 2 * np.sin(a + j * np.pi / 2))
                   for j in range(4)]
            draw.polygon(pts, fill=fill)
        else:
            r = size / 3
            draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=fill)
    # A face-specific number of bars along the bottom edge tells the faces
    # apart at a glance (1 to 6 bars).
    dark = _hsv_to_rgb255(hue, 1.0, v_lo)
    for j in range(face + 1):
        x0 = 14 + 22 * j
        draw.rectangle([x0, BLOCK_TILE - 30, x0 + 12, BLOCK_TILE - 10],
                       fill=dark)
    return image


def block_texture(colour):
    """A 3x2 atlas of the six faces (+x, -x, +y, -y, +z, -z), 768x512."""
    atlas = Image.new("RGB", (3 * BLOCK_TILE, 2 * BLOCK_TILE))
    for face in range(6):
        col, row = face % 3, face // 3
        atlas.paste(block_face_tile(colour, face),
                    (col * BLOCK_TILE, row * BLOCK_TILE))
    return atlas


def block_uv_rects():
    """UV rectangles of the atlas tiles, inset half a pixel against bleed."""
    w, h = 3 * BLOCK_TILE, 2 * BLOCK_TILE
    rects = []
    for face in range(6):
        col, row = face % 3, face // 3
        u0 = (col * BLOCK_TILE + 0.5) / w
        u1 = ((col + 1) * BLOCK_TILE - 0.5) / w
        # OBJ v runs upward; image rows run downward.
        v1 = 1.0 - (row * BLOCK_TILE + 0.5) / h
        v0 = 1.0 - ((row + 1) * BLOCK_TILE - 0.5) / h
        rects.append((u0, v0, u1, v1))
    return rects


def block_mesh(colour):
    m = MeshBuilder()
    m.box(f"block_{colour}", [0, 0, 0], [BLOCK_SIZE] * 3,
          uv_rects=block_uv_rects())
    return m


BLOCK_SDF = """<?xml version="1.0"?>
<!-- Generated by models/author_models.py from one template for all block
     colours; edit the template, not this file. -->
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
  <!-- A 2-inch (0.0508 m) wooden cube (NovaPlan block stacking and colour
       sorting, tasks.md section 2). The model frame and the body frame are at
       the cube centre, so a block resting on the table (top surface z = 0)
       has its origin at z = 0.0254. -->
  <model name="block_{colour}">
    <link name="block_{colour}">
      <inertial>
        <!-- 0.08 kg (wood, ~600 kg/m^3); solid cube I = m s^2 / 6. -->
        <mass>{mass}</mass>
        <inertia>
          <ixx>{inertia:.6e}</ixx><ixy>0</ixy><ixz>0</ixz>
          <iyy>{inertia:.6e}</iyy><iyz>0</iyz>
          <izz>{inertia:.6e}</izz>
        </inertia>
      </inertial>
      <visual name="visual">
        <!-- UV-mapped cube; block_{colour}.png is a 3x2 atlas of the faces,
             saturated base colour with a same-hue speckle for the point
             tracker. No SDF material, so the OBJ's MTL texture is used. -->
        <geometry>
          <mesh><uri>package://novaplan_models/scene/meshes/block_{colour}.obj</uri></mesh>
        </geometry>
      </visual>
      <collision name="collision">
        <geometry>
          <box><size>{size} {size} {size}</size></box>
        </geometry>
        <drake:proximity_properties>
          <!-- Wood on wood/rubber. Point contact (no hydroelastic
               properties), stiff enough that resting sag is ~10 um. -->
          <drake:mu_static>0.7</drake:mu_static>
          <drake:mu_dynamic>0.6</drake:mu_dynamic>
          <drake:point_contact_stiffness>1e5</drake:point_contact_stiffness>
          <drake:hunt_crossley_dissipation>10</drake:hunt_crossley_dissipation>
          <drake:relaxation_time>0.01</drake:relaxation_time>
        </drake:proximity_properties>
      </collision>
{corners}    </link>
  </model>
</sdf>
"""

# Small spheres at the cube corners, flush with the faces: they give point
# contact four support points on a face-down cube instead of the single deepest
# point that box-box contact reports (see test_models.py, the resting tests).
BLOCK_CORNER_RADIUS = 1e-3
BLOCK_CORNER_SDF = """      <collision name="corner_{index}">
        <pose>{x:.6f} {y:.6f} {z:.6f} 0 0 0</pose>
        <geometry><sphere><radius>{radius}</radius></sphere></geometry>
        <drake:proximity_properties>
          <drake:mu_static>0.7</drake:mu_static>
          <drake:mu_dynamic>0.6</drake:mu_dynamic>
          <drake:point_contact_stiffness>1e5</drake:point_contact_stiffness>
          <drake:hunt_crossley_dissipation>10</drake:hunt_crossley_dissipation>
          <drake:relaxation_time>0.01</drake:relaxation_time>
        </drake:proximity_properties>
      </collision>
"""
BLOCK_USE_CORNER_SPHERES = True


def block_sdf(colour, corner_spheres=BLOCK_USE_CORNER_SPHERES):
    corners = ""
    if corner_spheres:
        c = BLOCK_SIZE / 2 - BLOCK_CORNER_RADIUS
        index = 0
        for sx in (-1, 1):
            for sy in (-1, 1):
                for sz in (-1, 1):
                    corners += BLOCK_CORNER_SDF.format(
                        index=index, x=sx * c, y=sy * c, z=sz * c,
                        radius=BLOCK_CORNER_RADIUS)
                    index += 1
    return BLOCK_SDF.format(
        colour=colour, mass=BLOCK_MASS, size=BLOCK_SIZE,
        inertia=BLOCK_MASS * BLOCK_SIZE**2 / 6, corners=corners)


# Bins: open-top boxes, inner 0.15 x 0.15 x 0.06, walls and floor 5 mm.
BIN_INNER = (0.15, 0.15, 0.06)
BIN_WALL = 0.005
BIN_MASS = 0.2  # kg, a thin plastic container
BIN_COLOURS = ("red", "blue", "yellow")


def bin_boxes():
    """(centre, size) of the floor and four walls; model origin at the centre
    of the bottom face, so a bin standing on the table has z = 0."""
    ix, iy, iz = BIN_INNER
    t = BIN_WALL
    ox, oy, height = ix + 2 * t, iy + 2 * t, iz + t
    return [
        ((0, 0, t / 2), (ox, oy, t)),
        ((+(ix + t) / 2, 0, height / 2), (t, oy, height)),
        ((-(ix + t) / 2, 0, height / 2), (t, oy, height)),
        ((0, +(iy + t) / 2, height / 2), (ix, t, height)),
        ((0, -(iy + t) / 2, height / 2), (ix, t, height)),
    ]


def bin_inertia():
    """Composite inertia about the centre of mass, mass shared by volume."""
    boxes = bin_boxes()
    volumes = np.array([np.prod(s) for _, s in boxes])
    masses = BIN_MASS * volumes / volumes.sum()
    centres = np.array([c for c, _ in boxes], float)
    com = (masses[:, None] * centres).sum(0)
    inertia = np.zeros((3, 3))
    for mass, (c, s) in zip(masses, boxes):
        sx, sy, sz = s
        local = mass / 12 * np.diag([sy**2 + sz**2, sx**2 + sz**2,
                                     sx**2 + sy**2])
        d = np.asarray(c, float) - com
        inertia += local + mass * (d @ d * np.eye(3) - np.outer(d, d))
    return com, inertia


BIN_SDF_HEAD = """<?xml version="1.0"?>
<!-- Generated by models/author_models.py from one template for all bin
     colours; edit the template, not this file. -->
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
  <!-- An open-top sorting container for "Put each block into the container
       of the matching color." (tasks.md section 2): inner 0.15 x 0.15 x
       0.06 m, 5 mm walls and floor. Model/body origin at the centre of the
       bottom face (so it stands on the table at z = 0); the station welds it
       or leaves it free. -->
  <model name="bin_{colour}">
    <link name="bin_{colour}">
      <inertial>
        <pose>{com[0]:.6f} {com[1]:.6f} {com[2]:.6f} 0 0 0</pose>
        <mass>{mass}</mass>
        <inertia>
          <ixx>{I[0][0]:.6e}</ixx><ixy>0</ixy><ixz>0</ixz>
          <iyy>{I[1][1]:.6e}</iyy><iyz>0</iyz>
          <izz>{I[2][2]:.6e}</izz>
        </inertia>
      </inertial>
"""
BIN_PART_SDF = """      <visual name="{name}_visual">
        <pose>{c[0]:.6f} {c[1]:.6f} {c[2]:.6f} 0 0 0</pose>
        <geometry><box><size>{s[0]:.6f} {s[1]:.6f} {s[2]:.6f}</size></box></geometry>
        <material><diffuse>{rgb[0]:.3f} {rgb[1]:.3f} {rgb[2]:.3f} 1</diffuse></material>
      </visual>
      <collision name="{name}_collision">
        <pose>{c[0]:.6f} {c[1]:.6f} {c[2]:.6f} 0 0 0</pose>
        <geometry><box><size>{s[0]:.6f} {s[1]:.6f} {s[2]:.6f}</size></box></geometry>
        <drake:proximity_properties>
          <drake:mu_static>0.6</drake:mu_static>
          <drake:mu_dynamic>0.5</drake:mu_dynamic>
          <drake:point_contact_stiffness>1e5</drake:point_contact_stiffness>
          <drake:hunt_crossley_dissipation>10</drake:hunt_crossley_dissipation>
          <drake:relaxation_time>0.01</drake:relaxation_time>
        </drake:proximity_properties>
      </collision>
"""
BIN_TAIL = """    </link>
  </model>
</sdf>
"""


def bin_sdf(colour):
    com, inertia = bin_inertia()
    # A slightly less saturated tone than the blocks, so a block inside its
    # bin stays separable, but still inside the same hue class.
    rgb = colorsys.hsv_to_rgb(BLOCK_HUES[colour] / 360.0, 0.75, 0.7)
    text = BIN_SDF_HEAD.format(colour=colour, com=com, mass=BIN_MASS,
                               I=inertia)
    names = ["floor", "wall_px", "wall_nx", "wall_py", "wall_ny"]
    for name, (c, s) in zip(names, bin_boxes()):
        text += BIN_PART_SDF.format(name=name, c=c, s=s, rgb=rgb)
    return text + BIN_TAIL


# --------------------------------------------------------------------------
# Task models (issue 7): the colour-sorting slot, the cabinet and its drawers,
# the assembly board and pegs, the shape-sorter box, the mug and its rack,
# the cup and saucer, the watering can and the plant.
# --------------------------------------------------------------------------
#
# Contact: point contact under SAP at the plant's 1 ms step, as the blocks.
# Every shape is a primitive (box, cylinder, sphere) or one convex mesh
# (`drake:declare_convex`); concave parts (a board with holes, a slot, a
# drawer) are unions of boxes whose inner faces are exactly the hole or
# pocket. Free objects that stand on a flat bottom carry 1 mm support spheres
# flush with that bottom (the blocks' corner spheres): point contact then
# reports several support points instead of the single deepest one.
# Model frames are at the centre of the bottom face (an object standing on
# the table has z = 0), except where a model says otherwise.


@dc.dataclass(frozen=True)
class Contact:
    """The proximity properties of a collision geometry."""

    mu_static: float = 0.6
    mu_dynamic: float = 0.5
    stiffness: float = 1e5  # N/m: a 0.1 kg object sags ~10 um


WOOD = Contact(0.7, 0.6)
PLASTIC = Contact(0.6, 0.5)

PROXIMITY_SDF = """        <drake:proximity_properties>
          <drake:mu_static>{c.mu_static}</drake:mu_static>
          <drake:mu_dynamic>{c.mu_dynamic}</drake:mu_dynamic>
          <drake:point_contact_stiffness>{c.stiffness:.0f}</drake:point_contact_stiffness>
          <drake:hunt_crossley_dissipation>10</drake:hunt_crossley_dissipation>
          <drake:relaxation_time>0.01</drake:relaxation_time>
        </drake:proximity_properties>
"""

SUPPORT_SPHERE_RADIUS = 1e-3


@dc.dataclass
class Part:
    """One shape of a link: a visual, a collision geometry, or both."""

    name: str
    shape: str  # box | cylinder | sphere | mesh
    size: tuple = ()  # box (x, y, z); cylinder (radius, length); sphere (r,)
    xyz: tuple = (0.0, 0.0, 0.0)
    rpy: tuple = (0.0, 0.0, 0.0)
    rgb: tuple | None = None  # the visual's colour (None: the mesh's MTL)
    visual: bool = True
    collision: bool = True
    contact: Contact = PLASTIC
    mesh_file: str = ""  # mesh: path under models/scene/meshes/
    mesh: object = None  # mesh: its trimesh (for the inertia)
    massive: bool = True  # counts towards the mass distribution


def support_spheres(points_xy, prefix="support"):
    """Collision-only 1 mm spheres flush with the bottom face (z = 0)."""
    r = SUPPORT_SPHERE_RADIUS
    return [Part(f"{prefix}_{i}", "sphere", (r,), (x, y, r), visual=False,
                 massive=False)
            for i, (x, y) in enumerate(points_xy)]


def _ring_points(radius, count, phase=0.0):
    angles = phase + 2 * np.pi * np.arange(count) / count
    return [(radius * np.cos(a), radius * np.sin(a)) for a in angles]


def _box_corner_points(half_x, half_y):
    inset = SUPPORT_SPHERE_RADIUS
    return [(sx * (half_x - inset), sy * (half_y - inset))
            for sx in (-1, 1) for sy in (-1, 1)]


def _part_mass_properties(part):
    """(volume, centre, inertia per unit density about the centre), all in
    the link frame."""
    R = _rotation_rpy(*part.rpy)
    p = np.asarray(part.xyz, float)
    if part.shape == "box":
        sx, sy, sz = part.size
        volume = sx * sy * sz
        inertia = volume / 12 * np.diag([sy**2 + sz**2, sx**2 + sz**2,
                                         sx**2 + sy**2])
        centre = np.zeros(3)
    elif part.shape == "cylinder":
        r, length = part.size
        volume = np.pi * r**2 * length
        side = (3 * r**2 + length**2) / 12
        inertia = volume * np.diag([side, side, r**2 / 2])
        centre = np.zeros(3)
    elif part.shape == "sphere":
        (r,) = part.size
        volume = 4 / 3 * np.pi * r**3
        inertia = volume * 0.4 * r**2 * np.eye(3)
        centre = np.zeros(3)
    else:
        volume = float(part.mesh.volume)
        centre = np.asarray(part.mesh.center_mass, float)
        inertia = np.asarray(part.mesh.moment_inertia, float)
    return volume, R @ centre + p, R @ inertia @ R.T


def composite_inertia(parts, mass):
    """Mass shared by volume over the massive parts: (com, inertia about
    the com). Overlapping parts count twice, a small error for the
    dynamics of a rigid object."""
    items = [_part_mass_properties(p) for p in parts if p.massive]
    volumes = np.array([v for v, _, _ in items])
    density = mass / volumes.sum()
    com = sum(v * c for v, c, _ in items) / volumes.sum()
    inertia = np.zeros((3, 3))
    for volume, centre, unit_inertia in items:
        d = centre - com
        inertia += density * unit_inertia + density * volume * (
            d @ d * np.eye(3) - np.outer(d, d))
    return com, inertia


def _geometry_sdf(part, for_collision):
    if part.shape == "box":
        return ("<box><size>{:.6f} {:.6f} {:.6f}</size></box>"
                .format(*part.size))
    if part.shape == "cylinder":
        return ("<cylinder><radius>{:.6f}</radius><length>{:.6f}</length>"
                "</cylinder>".format(*part.size))
    if part.shape == "sphere":
        return "<sphere><radius>{:.6f}</radius></sphere>".format(*part.size)
    convex = "<drake:declare_convex/>" if for_collision else ""
    return (f"<mesh><uri>package://novaplan_models/scene/meshes/"
            f"{part.mesh_file}</uri>{convex}</mesh>")


def _pose_sdf(xyz, rpy):
    return "{:.6f} {:.6f} {:.6f} {:.6f} {:.6f} {:.6f}".format(*xyz, *rpy)


def model_sdf(name, parts, mass, description, model_pose=None, joint="",
              frames=()):
    """An SDF model with one link named like the model.

    `frames` are (name, xyz) points of interest attached to the link;
    `joint` is the SDF text of a joint to the world (a weld or a slide), and
    then `model_pose` places the model in the world.
    """
    com, inertia = composite_inertia(parts, mass)
    out = io.StringIO()
    out.write('<?xml version="1.0"?>\n')
    out.write("<!-- Generated by models/author_models.py; edit the "
              "generator, not this file. -->\n")
    out.write('<sdf version="1.9" xmlns:drake="http://drake.mit.edu">\n')
    out.write("  <!-- " + description.strip().replace("\n", "\n       ")
              + " -->\n")
    out.write(f'  <model name="{name}">\n')
    if model_pose is not None:
        out.write(f"    <pose>{_pose_sdf(*model_pose)}</pose>\n")
    out.write(f'    <link name="{name}">\n      <inertial>\n')
    out.write(f"        <pose>{_pose_sdf(com, (0, 0, 0))}</pose>\n")
    out.write(f"        <mass>{mass}</mass>\n        <inertia>\n")
    out.write("          <ixx>{:.6e}</ixx><ixy>{:.6e}</ixy><ixz>{:.6e}</ixz>\n"
              .format(inertia[0, 0], inertia[0, 1], inertia[0, 2]))
    out.write("          <iyy>{:.6e}</iyy><iyz>{:.6e}</iyz>\n"
              .format(inertia[1, 1], inertia[1, 2]))
    out.write("          <izz>{:.6e}</izz>\n".format(inertia[2, 2]))
    out.write("        </inertia>\n      </inertial>\n")
    for part in parts:
        pose = _pose_sdf(part.xyz, part.rpy)
        if part.visual:
            out.write(f'      <visual name="{part.name}_visual">\n')
            out.write(f"        <pose>{pose}</pose>\n")
            out.write(f"        <geometry>{_geometry_sdf(part, False)}"
                      "</geometry>\n")
            if part.rgb is not None:
                out.write("        <material><diffuse>{:.3f} {:.3f} {:.3f} 1"
                          "</diffuse></material>\n".format(*part.rgb))
            out.write("      </visual>\n")
        if part.collision:
            out.write(f'      <collision name="{part.name}_collision">\n')
            out.write(f"        <pose>{pose}</pose>\n")
            out.write(f"        <geometry>{_geometry_sdf(part, True)}"
                      "</geometry>\n")
            out.write(PROXIMITY_SDF.format(c=part.contact))
            out.write("      </collision>\n")
    out.write("    </link>\n")
    for frame_name, xyz in frames:
        out.write(f'    <frame name="{frame_name}" attached_to="{name}">\n')
        out.write(f"      <pose>{_pose_sdf(xyz, (0, 0, 0))}</pose>\n")
        out.write("    </frame>\n")
    out.write(joint)
    out.write("  </model>\n</sdf>\n")
    return out.getvalue()


def _fixed_to_world(name):
    return (f'    <joint name="{name}_weld" type="fixed">\n'
            f"      <parent>world</parent><child>{name}</child>\n"
            f"    </joint>\n")


def container_rgb(colour):
    """The bins' tone: less saturated than the blocks, same hue class."""
    return colorsys.hsv_to_rgb(BLOCK_HUES[colour] / 360.0, 0.75, 0.7)


# ----- textures and UV-mapped meshes ---------------------------------------

def speckle_texture(name, colour, width=256, height=256):
    """The blocks' look for any object: the saturated colour with a same-hue
    speckle (corners for the point tracker), seeded by name."""
    hue = BLOCK_HUES[colour]
    v_lo, v_hi = _VALUE_RANGE.get(colour, (0.42, 1.0))
    rng = _rng(f"speckle_{name}")
    image = Image.new("RGB", (width, height), _hsv_to_rgb255(hue, 0.92, 0.82))
    draw = ImageDraw.Draw(image)
    for k in range(int(110 * width * height / 65536)):
        value = (rng.uniform(v_lo, v_lo + 0.15) if k % 2 == 0
                 else rng.uniform(v_hi - 0.05, v_hi))
        fill = _hsv_to_rgb255(hue, rng.uniform(0.75, 1.0), value)
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        size = rng.uniform(6, 22)
        if rng.integers(2) == 0:
            w, h = size, rng.uniform(0.4, 1.0) * size
            draw.rectangle([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2],
                           fill=fill)
        else:
            r = size / 3
            draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=fill)
    return image


def regular_polygon(sides, apothem, phase=0.0):
    """Vertices (counter-clockwise) of a regular polygon whose edge normals
    point at phase + k 2 pi / sides."""
    circumradius = apothem / np.cos(np.pi / sides)
    angles = phase + (np.arange(sides) + 0.5) * 2 * np.pi / sides
    return circumradius * np.stack([np.cos(angles), np.sin(angles)], 1)


def prism_builder(material, polygon, height, chamfer=0.0, smooth=False):
    """A prism over a convex CCW polygon from z = 0 to `height`, with a 45
    degree chamfer of `chamfer` round the bottom edge; UVs wrap the side over
    v in [0.25, 1] and put the caps in v < 0.25."""
    polygon = np.asarray(polygon, float)
    n = len(polygon)
    radius = np.max(np.linalg.norm(polygon, axis=1))
    apothem = radius * np.cos(np.pi / n)
    rings = [(height, polygon)]
    if chamfer > 0:
        rings = [(0.0, polygon * (apothem - chamfer) / apothem),
                 (chamfer, polygon)] + rings
    else:
        rings = [(0.0, polygon)] + rings
    m = MeshBuilder()
    for (z0, ring0), (z1, ring1) in zip(rings[:-1], rings[1:]):
        for k in range(n):
            j = (k + 1) % n
            quad = np.array([[*ring0[k], z0], [*ring0[j], z0],
                             [*ring1[j], z1], [*ring1[k], z1]])
            if smooth:
                normals = []
                for v in quad:
                    radial = v[:2] / np.linalg.norm(v[:2])
                    slope = 1.0 if (z1 - z0) < height / 2 and chamfer else 0
                    normal = np.array([*radial, -slope])
                    normals.append(normal / np.linalg.norm(normal))
            else:
                normal = np.cross(quad[1] - quad[0], quad[3] - quad[0])
                normals = [normal / np.linalg.norm(normal)] * 4
            uvs = [[k / n, 0.25 + 0.75 * quad[0][2] / height],
                   [(k + 1) / n, 0.25 + 0.75 * quad[1][2] / height],
                   [(k + 1) / n, 0.25 + 0.75 * quad[2][2] / height],
                   [k / n, 0.25 + 0.75 * quad[3][2] / height]]
            m.add(material, quad, normals, [[0, 1, 2], [0, 2, 3]], uvs)
    for z, ring, sign, u0 in ((0.0, rings[0][1], -1.0, 0.5),
                              (height, polygon, 1.0, 0.0)):
        vertices = np.vstack([[0.0, 0.0, z], np.c_[ring, np.full(n, z)]])
        uvs = np.c_[u0 + 0.25 + 0.2 * vertices[:, 0] / radius,
                    0.125 + 0.1 * vertices[:, 1] / radius]
        faces = [[0, 1 + (k + 1) % n, 1 + k] if sign < 0 else
                 [0, 1 + k, 1 + (k + 1) % n] for k in range(n)]
        m.add(material, vertices, np.tile([0.0, 0.0, sign], (n + 1, 1)),
              faces, uvs)
    return m


def tube_builder(material, outer_radius, inner_radius, height, floor,
                 segments=40):
    """An open cup: outer wall, inner wall, rim, inner floor and bottom."""
    t = 2 * np.pi * np.arange(segments + 1) / segments
    c, s = np.cos(t), np.sin(t)
    m = MeshBuilder()
    for radius, z0, sign, v0, v1 in ((outer_radius, 0.0, 1.0, 0.25, 1.0),
                                     (inner_radius, floor, -1.0, 0.0, 0.25)):
        vertices, normals, uvs, faces = [], [], [], []
        for k in range(segments + 1):
            for z, v in ((z0, v0), (height, v1)):
                vertices.append([radius * c[k], radius * s[k], z])
                normals.append([sign * c[k], sign * s[k], 0.0])
                uvs.append([k / segments, v])
        for k in range(segments):
            a, b, cc, d = 2 * k, 2 * k + 2, 2 * k + 3, 2 * k + 1
            faces += ([[a, b, cc], [a, cc, d]] if sign > 0
                      else [[a, cc, b], [a, d, cc]])
        m.add(material, vertices, normals, faces, uvs)
    # Rim (annulus at the top), inner floor and bottom (discs).
    vertices, faces, uvs = [], [], []
    for k in range(segments + 1):
        vertices += [[inner_radius * c[k], inner_radius * s[k], height],
                     [outer_radius * c[k], outer_radius * s[k], height]]
        uvs += [[k / segments, 0.0], [k / segments, 0.02]]
    for k in range(segments):
        a, b, cc, d = 2 * k, 2 * k + 1, 2 * k + 3, 2 * k + 2
        faces += [[a, b, cc], [a, cc, d]]
    m.add(material, vertices, np.tile([0.0, 0.0, 1.0], (len(vertices), 1)),
          faces, uvs)
    for z, radius, sign in ((floor, inner_radius, 1.0),
                            (0.0, outer_radius, -1.0)):
        vertices = [[0.0, 0.0, z]] + [[radius * c[k], radius * s[k], z]
                                      for k in range(segments)]
        uvs = [[0.5 + 0.2 * v[0] / radius, 0.125 + 0.1 * v[1] / radius]
               for v in vertices]
        faces = [[0, 1 + k, 1 + (k + 1) % segments] if sign > 0 else
                 [0, 1 + (k + 1) % segments, 1 + k]
                 for k in range(segments)]
        m.add(material, vertices, np.tile([0.0, 0.0, sign], (len(vertices), 1)),
              faces, uvs)
    return m


def _textured_mesh_files(name, builder, colour):
    """{relative path: bytes} of an OBJ + MTL + speckle PNG named `name`."""
    return {
        f"scene/meshes/{name}.png": png_bytes(speckle_texture(name, colour)),
        f"scene/meshes/{name}.mtl": mtl_text(
            {name: ((1.0, 1.0, 1.0), f"{name}.png")}).encode(),
        f"scene/meshes/{name}.obj": builder.obj_text(
            f"{name}.mtl", name).encode(),
    }


def _builder_trimesh(builder):
    mesh = builder.to_trimesh()
    return trimesh.convex.convex_hull(mesh.vertices)


# ----- colour sorting: the low-tolerance yellow slot -----------------------

# NovaPlan's yellow container is "a tight fit" (tasks.md section 2): a square
# pocket 54 mm wide for the 50.8 mm block (1.6 mm clearance a side), 22 mm
# deep, in a 0.12 m square holder. The rim is flat and sharp: a block more
# than ~1.6 mm off, or yawed more than ~3.6 degrees, lands on it and stays.
SLOT_POCKET = 0.054
SLOT_DEPTH = 0.022
SLOT_FLOOR = 0.005
SLOT_OUTER = 0.12
SLOT_MASS = 0.3


def slot_parts(colour="yellow"):
    rgb = container_rgb(colour)
    half, pocket = SLOT_OUTER / 2, SLOT_POCKET / 2
    z = SLOT_FLOOR + SLOT_DEPTH / 2
    wall = half - pocket
    parts = [
        Part("floor", "box", (SLOT_OUTER, SLOT_OUTER, SLOT_FLOOR),
             (0, 0, SLOT_FLOOR / 2), rgb=rgb),
        Part("wall_px", "box", (wall, SLOT_OUTER, SLOT_DEPTH),
             (pocket + wall / 2, 0, z), rgb=rgb),
        Part("wall_nx", "box", (wall, SLOT_OUTER, SLOT_DEPTH),
             (-pocket - wall / 2, 0, z), rgb=rgb),
        Part("wall_py", "box", (SLOT_POCKET, wall, SLOT_DEPTH),
             (0, pocket + wall / 2, z), rgb=rgb),
        Part("wall_ny", "box", (SLOT_POCKET, wall, SLOT_DEPTH),
             (0, -pocket - wall / 2, z), rgb=rgb),
    ]
    return parts + support_spheres(_box_corner_points(half, half))


def slot_sdf(colour="yellow"):
    return model_sdf(
        f"slot_{colour}", slot_parts(colour), SLOT_MASS,
        f"""A low-tolerance sorting container (NovaPlan's tight yellow one,
tasks.md section 2): a {SLOT_OUTER} m square holder with a
{SLOT_POCKET} m square pocket {SLOT_DEPTH} m deep over a {SLOT_FLOOR} m
floor, for a 0.0508 m block. Origin at the centre of the bottom face.""")


# ----- hidden-object search and drawer opening: cabinet and drawers --------

# A one-row, two-drawer cabinet (NovaFlow's demo box is a two-drawer box of
# about 0.32 x 0.24 x 0.155 m, tasks.md section 3). Side by side rather than
# stacked, so an open drawer never covers the other one. The front faces +x
# (the camera stands at +x), so drawers pull out away from the arm's base;
# bar handles stand 65 mm proud of the fronts, so a top-down gripper opened
# to its full 85 mm stroke closes its fingers along x round a bar without
# touching the front.
CABINET_XY = (0.40, 0.0)  # world pose of the cabinet (welded, yaw 0)
CABINET_SIZE = (0.22, 0.36, 0.10)  # depth x, width y, height z
CABINET_PLATE = 0.01
DRAWER_SIDES = {"left": 1.0, "right": -1.0}  # the arm's left is +y
DRAWER_CENTRE_Y = 0.0875
DRAWER_SIZE = (0.20, 0.161, 0.076)  # depth, width, front height
DRAWER_BOTTOM = 0.012  # underside of the drawer floor
DRAWER_WALL = 0.006
DRAWER_WALL_HEIGHT = 0.037  # above the floor: low, so the camera sees in
DRAWER_FRONT = 0.012
DRAWER_TRAVEL = 0.13
DRAWER_DAMPING = 5.0  # N s / m
DRAWER_MASS = 0.4
HANDLE_OFFSET = 0.065  # bar centre in front of the drawer front
HANDLE_BAR = (0.012, 0.10, 0.012)
HANDLE_Z = DRAWER_BOTTOM + DRAWER_SIZE[2] / 2
CABINET_GREY = (0.80, 0.80, 0.78)
DRAWER_WOOD = (0.78, 0.74, 0.66)
HANDLE_BLACK = (0.06, 0.06, 0.06)
DRAWER_COLOURS = {"left": "purple", "right": "green"}


def cabinet_parts():
    depth, width, height = CABINET_SIZE
    t = CABINET_PLATE
    inner = height - 2 * t
    return [
        Part("bottom", "box", (depth, width, t), (0, 0, t / 2),
             rgb=CABINET_GREY, contact=WOOD),
        Part("top", "box", (depth, width, t), (0, 0, height - t / 2),
             rgb=CABINET_GREY, contact=WOOD),
        Part("side_left", "box", (depth, t, inner),
             (0, width / 2 - t / 2, height / 2), rgb=CABINET_GREY,
             contact=WOOD),
        Part("side_right", "box", (depth, t, inner),
             (0, -width / 2 + t / 2, height / 2), rgb=CABINET_GREY,
             contact=WOOD),
        Part("back", "box", (t, width - 2 * t, inner),
             (-depth / 2 + t / 2, 0, height / 2), rgb=CABINET_GREY,
             contact=WOOD),
        Part("divider", "box", (depth - t, t, inner),
             (t / 2, 0, height / 2), rgb=CABINET_GREY, contact=WOOD),
    ]


def cabinet_sdf():
    return model_sdf(
        "cabinet", cabinet_parts(), 3.0,
        f"""A two-drawer cabinet for the hidden-object search and drawer
opening (tasks.md sections 2 and 3): {CABINET_SIZE[0]} deep (x) by
{CABINET_SIZE[1]} wide (y) by {CABINET_SIZE[2]} m high, front at +x, welded
to the world at x {CABINET_XY[0]}, y {CABINET_XY[1]} (its drawers,
drawer_left.sdf and drawer_right.sdf, slide on joints to the world and are
placed to match). Origin at the centre of the bottom face.""",
        model_pose=((CABINET_XY[0], CABINET_XY[1], 0.0), (0, 0, 0)),
        joint=_fixed_to_world("cabinet"),
        frames=[("top_centre", (0.0, 0.0, CABINET_SIZE[2]))])


def drawer_front_builder(side):
    depth, width, front_height = DRAWER_SIZE
    m = MeshBuilder()
    m.box(f"drawer_{side}", [-DRAWER_FRONT / 2, 0,
                             DRAWER_BOTTOM + front_height / 2],
          [DRAWER_FRONT, width, front_height], uv_rects=[(0, 0, 1, 1)] * 6)
    return m


def drawer_parts(side):
    depth, width, front_height = DRAWER_SIZE
    t = DRAWER_WALL
    box_depth = depth - DRAWER_FRONT
    x_box = -DRAWER_FRONT - box_depth / 2
    z_wall = DRAWER_BOTTOM + t + DRAWER_WALL_HEIGHT / 2
    bar_x, bar_y, _ = HANDLE_BAR
    standoff = HANDLE_OFFSET - bar_x / 2
    front_mesh = _builder_trimesh(drawer_front_builder(side))
    return [
        # The textured front is a mesh visual; its collision is the box.
        Part("front_visual_mesh", "mesh", mesh_file=f"drawer_{side}.obj",
             mesh=front_mesh, collision=False),
        Part("front", "box", (DRAWER_FRONT, width, front_height),
             (-DRAWER_FRONT / 2, 0, DRAWER_BOTTOM + front_height / 2),
             visual=False, massive=False, contact=WOOD),
        Part("floor", "box", (box_depth, width, t),
             (x_box, 0, DRAWER_BOTTOM + t / 2), rgb=DRAWER_WOOD,
             contact=WOOD),
        Part("side_left", "box", (box_depth, t, DRAWER_WALL_HEIGHT),
             (x_box, width / 2 - t / 2, z_wall), rgb=DRAWER_WOOD,
             contact=WOOD),
        Part("side_right", "box", (box_depth, t, DRAWER_WALL_HEIGHT),
             (x_box, -width / 2 + t / 2, z_wall), rgb=DRAWER_WOOD,
             contact=WOOD),
        Part("back", "box", (t, width - 2 * t, DRAWER_WALL_HEIGHT),
             (-depth + t / 2, 0, z_wall), rgb=DRAWER_WOOD, contact=WOOD),
        Part("standoff_left", "box", (standoff, 0.010, 0.010),
             (standoff / 2, bar_y / 2 - 0.006, HANDLE_Z), rgb=HANDLE_BLACK),
        Part("standoff_right", "box", (standoff, 0.010, 0.010),
             (standoff / 2, -bar_y / 2 + 0.006, HANDLE_Z), rgb=HANDLE_BLACK),
        Part("handle", "box", HANDLE_BAR, (HANDLE_OFFSET, 0, HANDLE_Z),
             rgb=HANDLE_BLACK),
    ]


def drawer_sdf(side):
    name = f"drawer_{side}"
    y = DRAWER_SIDES[side] * DRAWER_CENTRE_Y
    x = CABINET_XY[0] + CABINET_SIZE[0] / 2
    joint = (f'    <joint name="{name}_slide" type="prismatic">\n'
             f"      <parent>world</parent><child>{name}</child>\n"
             f"      <axis>\n        <xyz>1 0 0</xyz>\n"
             f"        <limit><lower>0</lower><upper>{DRAWER_TRAVEL}</upper>"
             f"<effort>0</effort></limit>\n"
             f"        <dynamics><damping>{DRAWER_DAMPING}</damping>"
             f"</dynamics>\n      </axis>\n    </joint>\n")
    return model_sdf(
        name, drawer_parts(side), DRAWER_MASS,
        f"""The {side} drawer of cabinet.sdf: a {DRAWER_SIZE[0]} m deep box
with a {DRAWER_COLOURS[side]} front and a black bar handle {HANDLE_OFFSET} m
proud of it, on a prismatic joint to the world along +x (0 closed ..
{DRAWER_TRAVEL} m open, damping {DRAWER_DAMPING} N s/m, no actuator). The
model frame is on the closed front face at table height; the model pose
places it in the cabinet (CABINET_XY in author_models.py).""",
        model_pose=((x, y, 0.0), (0, 0, 0)), joint=joint,
        frames=[("handle_centre", (HANDLE_OFFSET, 0.0, HANDLE_Z)),
                ("floor_centre", (-DRAWER_FRONT - (DRAWER_SIZE[0]
                                                   - DRAWER_FRONT) / 2, 0.0,
                                  DRAWER_BOTTOM + DRAWER_WALL))])


# ----- assembly: the board with holes and the pegs -------------------------

# FMB-like (tasks.md section 1): pegs of three profiles at about the M pegs'
# size, 70 mm long (FMB's 100-150 mm shortened to the 85 mm stroke's reach),
# inserted 30 mm deep into a board. Clearance 0.75 mm a side (1.5 mm on the
# diameter); the pegs have a 1.5 mm x 45 degree chamfer round the bottom as
# the only lead-in. Profiles are sized so that no peg enters another's hole
# at any yaw (by at least 0.5 mm of interference; the round peg is 39.6 mm so
# that it is 0.55 mm too wide for the hexagon's hole while the hexagon's
# corners are 0.7 mm too far out for the round hole).
PEG_LENGTH = 0.07
PEG_CHAMFER = 0.0015
PEG_MASS = 0.08
PEG_CLEARANCE = 0.00075
# name -> (colour, sides, apothem, smooth); the round peg is a 32-gon.
PEGS = {
    "peg_yellow": ("yellow", 32, 0.0198, True),  # round, 39.6 mm
    "peg_blue": ("blue", 4, 0.018, False),  # square, 36 mm
    "peg_green": ("green", 6, 0.0185, False),  # hexagon, 37 mm across flats
}
PEG_PROFILES = {"peg_yellow": "round", "peg_blue": "square",
                "peg_green": "hexagon"}
# The holes: which peg, the sides of the hole polygon, and its y on the board.
BOARD_HOLES = {"peg_yellow": (32, 0.08), "peg_blue": (4, 0.0),
               "peg_green": (6, -0.08)}
BOARD_CELL = (0.12, 0.08)  # x, y of the board region round each hole
BOARD_FLOOR = 0.005
BOARD_DEPTH = 0.030  # hole depth above the floor
BOARD_XY = (0.60, 0.0)  # where the scenarios weld it


def peg_polygon(name):
    _, sides, apothem, _ = PEGS[name]
    return regular_polygon(sides, apothem)


def peg_builder(name):
    _, _, _, smooth = PEGS[name]
    return prism_builder(name, peg_polygon(name), PEG_LENGTH, PEG_CHAMFER,
                         smooth=smooth)


def peg_parts(name):
    mesh = _builder_trimesh(peg_builder(name))
    polygon = peg_polygon(name)
    step = max(1, len(polygon) // 8)
    apothem = PEGS[name][2]
    # Support spheres inside the chamfered bottom edge.
    scale = (apothem - PEG_CHAMFER - SUPPORT_SPHERE_RADIUS) / apothem
    points = [tuple(v * scale) for v in polygon[::step]]
    return [Part("body", "mesh", mesh_file=f"{name}.obj", mesh=mesh,
                 contact=WOOD)] + support_spheres(points)


def peg_sdf(name):
    colour, sides, apothem, _ = PEGS[name]
    return model_sdf(
        name, peg_parts(name), PEG_MASS,
        f"""A {PEG_PROFILES[name]} assembly peg ({colour}): a {sides}-sided
prism, {2 * apothem:.4f} m across the flats, {PEG_LENGTH} m long, with a
{PEG_CHAMFER} m chamfer round the bottom; one convex collision mesh plus
support spheres. Origin at the centre of the bottom face, z up the axis.""")


def board_hole_boxes(sides, apothem):
    """(name, centre xy, size xy, yaw) of the boxes round one hole, in the
    frame of its cell: four axis-aligned strips out to the cell's edges,
    starting at the hole polygon's extent, and (for a polygon other than an
    axis-aligned square) one slab outside each edge, thick and wide enough
    to close every gap between the polygon and the strips. Every box lies in
    the half-plane beyond one edge line, so none intrudes into the hole."""
    hx, hy = BOARD_CELL[0] / 2, BOARD_CELL[1] / 2
    polygon = regular_polygon(sides, apothem)
    ex, ey = np.max(np.abs(polygon), axis=0)
    boxes = [
        ("strip_px", ((ex + hx) / 2, 0.0), (hx - ex, 2 * hy), 0.0),
        ("strip_nx", (-(ex + hx) / 2, 0.0), (hx - ex, 2 * hy), 0.0),
        ("strip_py", (0.0, (ey + hy) / 2), (2 * ex, hy - ey), 0.0),
        ("strip_ny", (0.0, -(ey + hy) / 2), (2 * ex, hy - ey), 0.0),
    ]
    if sides != 4:
        reach = np.hypot(ex, ey)  # farthest point the strips leave open
        thickness = reach - apothem + 0.002
        half_width = reach * np.sin(np.pi / sides) + 0.002
        assert np.hypot(apothem + thickness, half_width) < min(hx, hy)
        for k in range(sides):
            angle = 2 * np.pi * k / sides
            d = apothem + thickness / 2
            boxes.append((f"slab_{k}", (d * np.cos(angle), d * np.sin(angle)),
                          (thickness, 2 * half_width), angle))
    return boxes


def board_parts(colour="red"):
    rgb = container_rgb(colour)
    width = BOARD_CELL[1] * len(BOARD_HOLES)
    parts = [Part("floor", "box", (BOARD_CELL[0], width, BOARD_FLOOR),
                  (0, 0, BOARD_FLOOR / 2), rgb=rgb, contact=WOOD)]
    z = BOARD_FLOOR + BOARD_DEPTH / 2
    for peg, (sides, y) in BOARD_HOLES.items():
        apothem = PEGS[peg][2] + PEG_CLEARANCE
        for name, (cx, cy), (sx, sy), yaw in board_hole_boxes(sides,
                                                              apothem):
            parts.append(Part(f"{peg}_{name}", "box", (sx, sy, BOARD_DEPTH),
                              (cx, cy + y, z), (0, 0, yaw), rgb=rgb,
                              contact=WOOD))
    return parts


def board_sdf(colour="red"):
    holes = ", ".join(f"{PEG_PROFILES[p]} for {p} at y {y:+.2f}"
                      for p, (_, y) in BOARD_HOLES.items())
    return model_sdf(
        f"board_{colour}", board_parts(colour), 2.0,
        f"""An FMB-like assembly board ({colour}, tasks.md section 1):
{BOARD_CELL[0]} x {BOARD_CELL[1] * len(BOARD_HOLES):.2f} x
{BOARD_FLOOR + BOARD_DEPTH} m with three holes {BOARD_DEPTH} m deep over a
{BOARD_FLOOR} m floor, {PEG_CLEARANCE} m clearance a side: {holes}. The
top layer is boxes whose inner faces are exactly the hole polygons (see
board_hole_boxes in author_models.py). Origin at the centre of the bottom
face; frames hole_<peg> sit at the centre of each hole's floor.""",
        frames=[(f"hole_{p}", (0.0, y, BOARD_FLOOR))
                for p, (_, y) in BOARD_HOLES.items()])


# ----- block insertion: the shape-sorter box -------------------------------

# NovaFlow's "yellow block insertion" (tasks.md section 3): a hollow box
# whose lid has a square hole 54 mm wide (1.6 mm clearance a side for the
# 2-inch block); the block goes through the lid and drops inside.
SORTER_OUTER = (0.14, 0.14, 0.09)
SORTER_WALL = 0.006
SORTER_FLOOR = 0.005
SORTER_LID = 0.008
SORTER_HOLE = 0.054
SORTER_MASS = 0.5


def sorter_parts(colour="purple"):
    rgb = container_rgb(colour)
    sx, sy, sz = SORTER_OUTER
    t = SORTER_WALL
    wall_height = sz - SORTER_FLOOR - SORTER_LID
    z_wall = SORTER_FLOOR + wall_height / 2
    z_lid = sz - SORTER_LID / 2
    hole = SORTER_HOLE / 2
    lid_x = sx / 2 - hole
    lid_y = sy / 2 - hole
    parts = [
        Part("floor", "box", (sx, sy, SORTER_FLOOR), (0, 0, SORTER_FLOOR / 2),
             rgb=rgb),
        Part("wall_px", "box", (t, sy, wall_height), (sx / 2 - t / 2, 0,
                                                      z_wall), rgb=rgb),
        Part("wall_nx", "box", (t, sy, wall_height), (-sx / 2 + t / 2, 0,
                                                      z_wall), rgb=rgb),
        Part("wall_py", "box", (sx - 2 * t, t, wall_height),
             (0, sy / 2 - t / 2, z_wall), rgb=rgb),
        Part("wall_ny", "box", (sx - 2 * t, t, wall_height),
             (0, -sy / 2 + t / 2, z_wall), rgb=rgb),
        Part("lid_px", "box", (lid_x, sy, SORTER_LID),
             (hole + lid_x / 2, 0, z_lid), rgb=rgb),
        Part("lid_nx", "box", (lid_x, sy, SORTER_LID),
             (-hole - lid_x / 2, 0, z_lid), rgb=rgb),
        Part("lid_py", "box", (SORTER_HOLE, lid_y, SORTER_LID),
             (0, hole + lid_y / 2, z_lid), rgb=rgb),
        Part("lid_ny", "box", (SORTER_HOLE, lid_y, SORTER_LID),
             (0, -hole - lid_y / 2, z_lid), rgb=rgb),
    ]
    return parts + support_spheres(_box_corner_points(sx / 2, sy / 2))


def sorter_sdf(colour="purple"):
    return model_sdf(
        f"box_{colour}", sorter_parts(colour), SORTER_MASS,
        f"""A shape-sorter box ({colour}) for NovaFlow's block insertion
(tasks.md section 3): {SORTER_OUTER[0]} x {SORTER_OUTER[1]} x
{SORTER_OUTER[2]} m, hollow, its lid pierced by a {SORTER_HOLE} m square
hole for a 0.0508 m block. Origin at the centre of the bottom face; frame
hole_centre at the middle of the hole, on top of the lid.""",
        frames=[("hole_centre", (0.0, 0.0, SORTER_OUTER[2]))])


# ----- mug hanging: the mug and the rack -----------------------------------

MUG_RADIUS = 0.035
MUG_INNER_RADIUS = 0.030
MUG_HEIGHT = 0.085
MUG_FLOOR = 0.006
MUG_MASS = 0.3
# The handle on the +y side: a D of three boxes; its opening, in the mug
# frame, spans y 0.035..0.057 and z 0.024..0.066 and is 12 mm wide in x.
MUG_HANDLE_WIDTH = 0.012
MUG_HANDLE_BAR = 0.008
MUG_HANDLE_OPENING = ((MUG_RADIUS, 0.057), (0.024, 0.066))  # (y), (z)


def mug_builder(name):
    return tube_builder(name, MUG_RADIUS, MUG_INNER_RADIUS, MUG_HEIGHT,
                        MUG_FLOOR)


def cup_like_parts(name, radius, height, extra=()):
    """A cup's parts: the textured open-cup visual `name`.obj, a solid
    cylinder for collision, `extra` parts and support spheres."""
    mesh = trimesh.creation.cylinder(radius=radius, height=height)
    mesh.apply_translation([0, 0, height / 2])
    return ([Part("body_visual_mesh", "mesh", mesh_file=f"{name}.obj",
                  mesh=mesh, collision=False),
             Part("body", "cylinder", (radius, height), (0, 0, height / 2),
                  visual=False, massive=False)]
            + list(extra)
            + support_spheres(_ring_points(radius - SUPPORT_SPHERE_RADIUS,
                                           8)))


def mug_parts():
    rgb = container_rgb("red")
    (y0, y1), (z0, z1) = MUG_HANDLE_OPENING
    bar = MUG_HANDLE_BAR
    width = MUG_HANDLE_WIDTH
    connector = y1 + bar - (MUG_RADIUS - 0.002)
    yc = (MUG_RADIUS - 0.002 + y1 + bar) / 2
    handle = [
        Part("handle_top", "box", (width, connector, bar),
             (0, yc, z1 + bar / 2), rgb=rgb),
        Part("handle_bottom", "box", (width, connector, bar),
             (0, yc, z0 - bar / 2), rgb=rgb),
        Part("handle_outer", "box", (width, bar, z1 - z0 + 2 * bar),
             (0, y1 + bar / 2, (z0 + z1) / 2), rgb=rgb),
    ]
    return cup_like_parts("mug_red", MUG_RADIUS, MUG_HEIGHT, handle)


def mug_sdf():
    (y0, y1), (z0, z1) = MUG_HANDLE_OPENING
    return model_sdf(
        "mug_red", mug_parts(), MUG_MASS,
        f"""A red mug for NovaFlow's mug hanging (tasks.md section 3):
{2 * MUG_RADIUS} m across, {MUG_HEIGHT} m tall, a D handle on its +y side
whose opening spans y {y0}..{y1} and z {z0}..{z1} m ({MUG_HANDLE_WIDTH} m
wide in x). Collision: a solid cylinder, the handle's boxes and support
spheres; the visual is an open, textured cup. Origin at the centre of the
bottom face; frame handle_opening at the middle of the opening.""",
        frames=[("handle_opening", (0.0, (y0 + y1) / 2, (z0 + z1) / 2))])


RACK_BASE = (0.14, 0.14, 0.012)
RACK_POST = (0.016, 0.016, 0.25)
RACK_ARM_RADIUS = 0.005
RACK_ARM_LENGTH = 0.11
RACK_ARM_Z = 0.20
RACK_KNOB_RADIUS = 0.007
RACK_MASS = 1.5


def rack_parts(colour="blue"):
    rgb = container_rgb(colour)
    bx, by, bz = RACK_BASE
    px, py, pz = RACK_POST
    root = -px / 2
    tip = root - RACK_ARM_LENGTH
    return [
        Part("base", "box", RACK_BASE, (0, 0, bz / 2), rgb=rgb),
        Part("post", "box", RACK_POST, (0, 0, bz + pz / 2), rgb=rgb),
        Part("arm", "box", (RACK_ARM_LENGTH, 2 * RACK_ARM_RADIUS,
                            2 * RACK_ARM_RADIUS),
             ((root + tip) / 2, 0, RACK_ARM_Z), rgb=rgb),
        Part("knob", "sphere", (RACK_KNOB_RADIUS,), (tip, 0, RACK_ARM_Z),
             rgb=rgb),
    ] + support_spheres(_box_corner_points(bx / 2, by / 2))


def rack_sdf(colour="blue"):
    root = -RACK_POST[0] / 2
    return model_sdf(
        f"rack_{colour}", rack_parts(colour), RACK_MASS,
        f"""A mug rack ({colour}): a {RACK_BASE[0]} m square base, a post
{RACK_BASE[2] + RACK_POST[2]:.3f} m tall and one horizontal arm
{RACK_ARM_LENGTH} m long along -x at
z {RACK_ARM_Z} with a knob at its tip so a hung mug cannot slide off.
The arm is square ({2 * RACK_ARM_RADIUS} m): a handle resting on it pivots on
an edge and settles, where on a round bar a hung mug rolls and swings on.
Origin at the centre of the bottom face; frames arm_root and arm_tip on the
arm's axis.""",
        frames=[("arm_root", (root, 0.0, RACK_ARM_Z)),
                ("arm_tip", (root - RACK_ARM_LENGTH, 0.0, RACK_ARM_Z))])


# ----- cup on saucer -------------------------------------------------------

CUP_RADIUS = 0.03
CUP_INNER_RADIUS = 0.026
CUP_HEIGHT = 0.06
CUP_FLOOR = 0.005
CUP_MASS = 0.15
SAUCER_RADIUS = 0.07
SAUCER_THICKNESS = 0.01
SAUCER_MASS = 0.25


def cup_builder(name):
    return tube_builder(name, CUP_RADIUS, CUP_INNER_RADIUS, CUP_HEIGHT,
                        CUP_FLOOR)


def cup_sdf(colour="green"):
    name = f"cup_{colour}"
    return model_sdf(
        name, cup_like_parts(name, CUP_RADIUS, CUP_HEIGHT), CUP_MASS,
        f"""A {colour} cup without a handle for NovaFlow's cup on saucer
(tasks.md section 3): {2 * CUP_RADIUS} m across, {CUP_HEIGHT} m tall.
Collision: a solid cylinder and support spheres; the visual is an open,
textured cup. Origin at the centre of the bottom face.""")


def saucer_parts(colour="yellow"):
    rgb = container_rgb(colour)
    return [Part("plate", "cylinder", (SAUCER_RADIUS, SAUCER_THICKNESS),
                 (0, 0, SAUCER_THICKNESS / 2), rgb=rgb)] + support_spheres(
        _ring_points(SAUCER_RADIUS - 0.002, 8))


def saucer_sdf(colour="yellow"):
    return model_sdf(
        f"saucer_{colour}", saucer_parts(colour), SAUCER_MASS,
        f"""A {colour} saucer: a disc {2 * SAUCER_RADIUS} m across and
{SAUCER_THICKNESS} m thick. Origin at the centre of the bottom face.""")


# ----- plant watering: the watering can and the plant ----------------------

CAN_RADIUS = 0.034  # 68 mm: within the 2F-85 stroke with its margins
CAN_HEIGHT = 0.09
CAN_MASS = 0.4
# The handle is a bar across the top along y (fingers close along x round
# it, so the can pitches forward about the bar's axis without slipping).
CAN_HANDLE_BAR = (0.012, 0.07, 0.012)
CAN_HANDLE_Z = 0.134
CAN_POST = 0.010
CAN_POST_Y = 0.03
CAN_SPOUT_ROOT = (0.03, 0.025)  # x, z
CAN_SPOUT_END = (0.13, 0.12)
CAN_SPOUT_WIDTH = 0.014
CAN_ROSE = (0.014, 0.012)  # radius, length


def can_builder(name):
    return prism_builder(name, regular_polygon(32, CAN_RADIUS
                                               * np.cos(np.pi / 32)),
                         CAN_HEIGHT, smooth=True)


def can_spout_tip():
    direction = np.subtract(CAN_SPOUT_END, CAN_SPOUT_ROOT)
    direction = direction / np.linalg.norm(direction)
    tip = np.add(CAN_SPOUT_END, CAN_ROSE[1] * direction)
    return (float(tip[0]), 0.0, float(tip[1]))


def can_parts(colour="blue"):
    rgb = container_rgb(colour)
    (x0, z0), (x1, z1) = CAN_SPOUT_ROOT, CAN_SPOUT_END
    length = np.hypot(x1 - x0, z1 - z0)
    pitch = -np.arctan2(z1 - z0, x1 - x0)  # a box's +x turned up
    direction = np.array([x1 - x0, z1 - z0]) / length
    rose = np.array([x1, z1]) + CAN_ROSE[1] / 2 * direction
    post_height = CAN_HANDLE_Z - CAN_HANDLE_BAR[2] / 2 - CAN_HEIGHT
    tank_mesh = _builder_trimesh(can_builder(f"can_{colour}"))
    return [
        Part("tank_visual_mesh", "mesh", mesh_file=f"can_{colour}.obj",
             mesh=tank_mesh, collision=False),
        Part("tank", "cylinder", (CAN_RADIUS, CAN_HEIGHT),
             (0, 0, CAN_HEIGHT / 2), visual=False, massive=False),
        Part("spout", "box", (length, CAN_SPOUT_WIDTH, CAN_SPOUT_WIDTH),
             ((x0 + x1) / 2, 0, (z0 + z1) / 2), (0, pitch, 0), rgb=rgb),
        Part("rose", "cylinder", CAN_ROSE, (rose[0], 0, rose[1]),
             (0, np.pi / 2 + pitch, 0), rgb=rgb),
        Part("post_left", "box", (CAN_POST, CAN_POST, post_height),
             (0, CAN_POST_Y, CAN_HEIGHT + post_height / 2), rgb=rgb),
        Part("post_right", "box", (CAN_POST, CAN_POST, post_height),
             (0, -CAN_POST_Y, CAN_HEIGHT + post_height / 2), rgb=rgb),
        Part("handle", "box", CAN_HANDLE_BAR, (0, 0, CAN_HANDLE_Z), rgb=rgb),
    ] + support_spheres(_ring_points(CAN_RADIUS - SUPPORT_SPHERE_RADIUS, 8))


def can_sdf(colour="blue"):
    return model_sdf(
        f"can_{colour}", can_parts(colour), CAN_MASS,
        f"""A {colour} watering can for NovaFlow's plant watering (tasks.md
section 3): a tank {2 * CAN_RADIUS} m across and {CAN_HEIGHT} m tall, a
spout rising at 45 degrees along +x to a rose, and a bar handle across the
top along y at z {CAN_HANDLE_Z}. Pouring is pitching +x down. Origin at the
centre of the bottom face; frame spout_tip at the end of the rose.""",
        frames=[("spout_tip", can_spout_tip())])


POT_RADIUS = 0.055
POT_HEIGHT = 0.09
PLANT_MASS = 1.2
TERRACOTTA = colorsys.hsv_to_rgb(BLOCK_HUES["orange"] / 360.0, 0.8, 0.75)
SOIL = (0.22, 0.15, 0.10)
LEAF = colorsys.hsv_to_rgb(BLOCK_HUES["green"] / 360.0, 0.8, 0.55)
# Foliage (visual only: leaves do not stop a can): (x, y, z, radius).
FOLIAGE = ((0.0, 0.0, 0.13, 0.035), (0.025, 0.015, 0.115, 0.025),
           (-0.02, -0.02, 0.12, 0.028), (0.0, -0.028, 0.108, 0.022),
           (-0.018, 0.022, 0.112, 0.022))


def plant_parts():
    parts = [
        Part("pot", "cylinder", (POT_RADIUS, POT_HEIGHT),
             (0, 0, POT_HEIGHT / 2), rgb=TERRACOTTA),
        Part("soil", "cylinder", (POT_RADIUS - 0.004, 0.004),
             (0, 0, POT_HEIGHT - 0.001), rgb=SOIL, collision=False,
             massive=False),
        Part("stem", "cylinder", (0.004, 0.04), (0, 0, POT_HEIGHT + 0.02),
             rgb=LEAF, collision=False, massive=False),
    ]
    for i, (x, y, z, r) in enumerate(FOLIAGE):
        parts.append(Part(f"leaf_{i}", "sphere", (r,), (x, y, z), rgb=LEAF,
                          collision=False, massive=False))
    return parts + support_spheres(_ring_points(POT_RADIUS - 0.002, 8))


def plant_sdf():
    return model_sdf(
        "plant", plant_parts(), PLANT_MASS,
        f"""A potted plant to water: a terracotta pot {2 * POT_RADIUS} m
across and {POT_HEIGHT} m tall (the collision geometry) with green foliage
above it (visual only). Origin at the centre of the bottom face; frame
pot_rim_centre at the middle of the pot's top.""",
        frames=[("pot_rim_centre", (0.0, 0.0, POT_HEIGHT))])


def task_model_files():
    """{relative path: bytes} of the task models (issue 7)."""
    files = {}
    files["scene/slot_yellow.sdf"] = slot_sdf().encode()
    files["scene/cabinet.sdf"] = cabinet_sdf().encode()
    for side in DRAWER_SIDES:
        files.update(_textured_mesh_files(f"drawer_{side}",
                                          drawer_front_builder(side),
                                          DRAWER_COLOURS[side]))
        files[f"scene/drawer_{side}.sdf"] = drawer_sdf(side).encode()
    for name in PEGS:
        files.update(_textured_mesh_files(name, peg_builder(name),
                                          PEGS[name][0]))
        files[f"scene/{name}.sdf"] = peg_sdf(name).encode()
    files["scene/board_red.sdf"] = board_sdf().encode()
    files["scene/box_purple.sdf"] = sorter_sdf().encode()
    files.update(_textured_mesh_files("mug_red", mug_builder("mug_red"),
                                      "red"))
    files["scene/mug_red.sdf"] = mug_sdf().encode()
    files["scene/rack_blue.sdf"] = rack_sdf().encode()
    files.update(_textured_mesh_files("cup_green", cup_builder("cup_green"),
                                      "green"))
    files["scene/cup_green.sdf"] = cup_sdf().encode()
    files["scene/saucer_yellow.sdf"] = saucer_sdf().encode()
    files.update(_textured_mesh_files("can_blue", can_builder("can_blue"),
                                      "blue"))
    files["scene/can_blue.sdf"] = can_sdf().encode()
    files["scene/plant.sdf"] = plant_sdf().encode()
    return files


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------


def generate_files():
    """All generated files as {path relative to models/: bytes}."""
    files = {}
    files["fr3/meshes/fr3.mtl"] = mtl_text(FR3_MATERIALS).encode()
    for index, mesh in fr3_link_meshes().items():
        name = f"fr3_link{index}"
        files[f"fr3/meshes/{name}.obj"] = mesh.obj_text(
            "fr3.mtl", name).encode()

    files["scene/meshes/table_top.png"] = png_bytes(wood_texture())
    files["scene/meshes/table_top.mtl"] = mtl_text(
        {"table_wood": ((1.0, 1.0, 1.0), "table_top.png")}).encode()
    files["scene/meshes/table_top.obj"] = table_top_mesh().obj_text(
        "table_top.mtl", "table_top").encode()

    for colour in BLOCK_HUES:
        name = f"block_{colour}"
        files[f"scene/meshes/{name}.png"] = png_bytes(block_texture(colour))
        files[f"scene/meshes/{name}.mtl"] = mtl_text(
            {name: ((1.0, 1.0, 1.0), f"{name}.png")}).encode()
        files[f"scene/meshes/{name}.obj"] = block_mesh(colour).obj_text(
            f"{name}.mtl", name).encode()
        files[f"scene/{name}.sdf"] = block_sdf(colour).encode()
    for colour in BIN_COLOURS:
        files[f"scene/bin_{colour}.sdf"] = bin_sdf(colour).encode()
    files.update(task_model_files())
    return files


def main():
    # Face counts and extents of the FR3 shells, as a check on the shapes.
    for index, mesh in fr3_link_meshes().items():
        shell = mesh.to_trimesh()
        print(f"fr3_link{index}: {len(shell.faces)} faces, bounds "
              f"{np.round(shell.bounds, 3).tolist()}")
    files = generate_files()
    for relative, data in sorted(files.items()):
        path = MODELS_DIR / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        print(f"{len(data):9d}  {relative}")
    print(f"{sum(len(d) for d in files.values()):9d}  total bytes")


if __name__ == "__main__":
    main()
