// The dense SDF grid's layout, shared by every kernel that indexes it (flexicubes.comp,
// geo_losses.comp, triplane_mlp.comp's grid mode; host: geometry::sdf_grid): an (N+1)³ grid of
// vertices stored x-major, flat index (x·(N+1) + y)·(N+1) + z, vertex (i, j, k) at
// (i/N − 0.5)·scale.
#ifndef DIMER_GRID_GLSL
#define DIMER_GRID_GLSL

// Flat index of grid vertex v, r1 = N + 1 vertices per side.
uint grid_index(uvec3 v, uint r1) {
    return (v.x * r1 + v.y) * r1 + v.z;
}

#endif
