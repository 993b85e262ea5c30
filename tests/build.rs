fn main() {
    build_rpath::bake(&["DEP_TCH_LIBTORCH_LIB", "MUJOCO_DYNAMIC_LINK_DIR", "ILQ_HDF5_LIB_DIR"]);
}
