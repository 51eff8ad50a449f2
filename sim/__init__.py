"""The simulated rig: calibrated multi-camera captures of synthetic and scanned products.

A capture station with a turntable under a product plate, rings of fixed cameras, a top
camera, softbox lights and a lit cyclorama, rendered headless with pyrender (EGL through Mesa).
Everything in millimetres, OpenCV camera convention; the capture folder it writes is described
in ``docs/sim.md``.

Public API (import from the submodules; importing :mod:`sim` itself loads nothing heavy):

``sim.rig``
    ``rig_preset(name="default"|"ci", width=None, height=None, turntable_deg=None) -> Rig``;
    ``build_rig(...)``; ``Rig`` (``cameras``, ``turntable_deg``, ``plate``, ``lights``,
    ``views(skip_cameras=()) -> list[View]``, ``description(views)`` (the
    ``rigformat.RigDescription``), ``to_json(views)``, ``camera(id)``, ``camera_index(id)``);
    ``write_rig_json``, ``write_colmap``; ``project``. ``Camera``, ``Light`` and ``Marker`` are
    ``rigformat``'s, which owns ``rig.json`` (its fields are documented there). ``rig.json``
    carries a ``lights`` list: ``channel`` (index into ``light_levels``), ``name``, ``type``
    (``directional`` | ``backdrop``), ``pose`` (4x4 light-to-rig), ``max_intensity``, ``color``.
``sim.products``
    ``from_archetype(code, params=None)``, ``random_product(rng)``, ``from_mesh_file(path)``,
    ``from_trimesh(mesh, name)`` -> ``Product`` (mesh in the product frame, mm);
    ``make_appearance(rng, mesh, kind=None)`` -> ``Appearance``.
``sim.render``
    ``build_scene(product, rig, seed, degradations=None, yaw_deg=None, offset_mm=None,
    appearance=None) -> SimScene``: the scene of one capture from (product, rig, seed).

    ``SimScene.render_view(camera_id: str, turntable_deg: float, light_levels, noise_seed: int)
    -> numpy.ndarray`` (h, w, 3) uint8 in **RGB** channel order, deterministic for the same
    arguments; ``light_levels`` is a sequence of floats 0..1, one per ``rig.json`` light
    channel (``None``: all on). ``SimScene.render_truth(camera_id, turntable_deg) -> (mask,
    depth)``. Scenes may be rendered from any thread (one shared OpenGL context, locked);
    ``release_renderers()`` frees it.

    ``view_noise_seed(capture_seed, camera_index, turntable_index) -> int``: the noise seed of
    each view, used by ``station sim capture`` and by captures through the emulated devices
    alike, so both produce byte-identical images for the same capture seed.
``sim.capture``
    ``simulate_capture(out_dir, product=None, rig="default", seed=0, *, params=None,
    yaw_deg=None, offset_mm=None, appearance=None, degradations=None, light_levels=None,
    truth=True, depth=True) -> Path``: one whole capture folder. For a capture assembled from
    device images: ``capture_views(scene)``, ``write_image(path, rgb)`` (the PNG as
    ``simulate_capture`` writes it), ``write_calibration(out_dir, rig, views)`` (``rig.json``
    + ``colmap/``), ``write_truth(out_dir, scene, views)`` (``truth/``),
    ``capture_record(...)`` + ``write_capture_json(out_dir, record)``.
``sim.contact``
    ``contact_sheet(capture_dir, out_path, turntable_index=0)``: one labelled grid of a
    capture's images (``station sim sheet``).
``sim.degrade``
    ``Degradations`` (sensor noise on by default; blur, exposure variation, off calibration,
    missing cameras as options).
``sim.errors``
    ``SimError`` -> ``RigError``, ``ProductError``, ``RenderError``.

The ``ci`` rig preset (640x480, 3 rings x 8 + top, one turntable position; pass
``turntable_deg`` for more) is the small fast rig for tests.
"""
