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

Everything is deterministic: numbers are written with fixed precision, random
patterns come from generators seeded by name, and PNGs are written without
time stamps, so running the script twice gives identical bytes.
"""

import colorsys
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
