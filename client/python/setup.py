"""Build hook: the gRPC stubs are generated from the repository's proto/ at build time.

`pip install ./client/python` runs this from the checkout, where the protos are at
../../proto; an sdist carries a copy in proto/ (see `sdist` below). The stubs go to
lesv/v1/ in the build directory only: the source tree holds no generated code.
"""

import glob
import os
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = os.path.dirname(os.path.abspath(__file__))
CANDIDATES = [os.path.join(HERE, "..", "..", "proto"), os.path.join(HERE, "proto")]


def proto_root():
    for root in CANDIDATES:
        if glob.glob(os.path.join(root, "lesv", "v1", "*.proto")):
            return os.path.normpath(root)
    raise SystemExit(
        "lesv: no lesv/v1/*.proto found in " + " or ".join(map(os.path.normpath, CANDIDATES))
    )


def generate(root, out):
    """protoc (grpcio-tools' bundled one) for messages, type stubs and gRPC stubs."""
    from grpc_tools import protoc
    import grpc_tools

    protos = sorted(glob.glob(os.path.join(root, "lesv", "v1", "*.proto")))
    well_known = os.path.join(os.path.dirname(grpc_tools.__file__), "_proto")
    os.makedirs(os.path.join(out, "lesv", "v1"), exist_ok=True)
    args = [
        "protoc",
        "-I" + root,
        "-I" + well_known,
        "--python_out=" + out,
        "--pyi_out=" + out,
        "--grpc_python_out=" + out,
    ] + [os.path.relpath(p, root) for p in protos]
    cwd = os.getcwd()
    os.chdir(root)  # protoc wants the files relative to an include root
    try:
        if protoc.main(args) != 0:
            raise SystemExit("lesv: protoc failed on " + ", ".join(protos))
    finally:
        os.chdir(cwd)
    init = os.path.join(out, "lesv", "v1", "__init__.py")
    with open(init, "w") as f:
        f.write('"""Generated from proto/lesv/v1 at build time; do not edit."""\n')


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        generate(proto_root(), os.path.abspath(self.build_lib))


class SdistWithProtos(sdist):
    def make_release_tree(self, base_dir, files):
        super().make_release_tree(base_dir, files)
        root = proto_root()
        for proto in glob.glob(os.path.join(root, "lesv", "v1", "*.proto")):
            target = os.path.join(base_dir, "proto", "lesv", "v1")
            os.makedirs(target, exist_ok=True)
            shutil.copy(proto, target)


setup(cmdclass={"build_py": BuildWithStubs, "sdist": SdistWithProtos})
