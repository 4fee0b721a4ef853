//! The model's key list against the official checkpoint's (§7.2).

use dimer::model::{expected_keys, Config};

#[test]
fn official_key_list_has_511_tensors_and_378m_parameters() {
    let keys = expected_keys(&Config::official());
    assert_eq!(keys.len(), 511);
    let params: usize = keys.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    assert_eq!(params, 378_524_950);
    let get = |n: &str| keys.iter().find(|(k, _)| k == n).map(|(_, s)| s.clone()).unwrap();
    assert_eq!(get("encoder.model.embeddings.position_embeddings"), vec![1, 197, 768]);
    assert_eq!(get("transformer.layers.15.self_attn.in_proj_weight"), vec![3072, 1024]);
    assert_eq!(get("transformer.layers.3.cross_attn.k_proj_weight"), vec![1024, 768]);
    assert_eq!(get("transformer.deconv.weight"), vec![1024, 80, 2, 2]);
    assert_eq!(get("synthesizer.decoder.net_material.6.weight"), vec![2, 64]);
    assert_eq!(get("encoder.model.encoder.layer.11.adaLN_modulation.1.weight"), vec![3072, 768]);
    let mut names: Vec<&String> = keys.iter().map(|(k, _)| k).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 511, "names are unique");
}

#[test]
fn small_configs_keep_the_structure() {
    for c in [Config::small(), Config::tiny()] {
        assert_eq!(c.input_res % c.patch, 0);
        assert_eq!(c.enc_dim % c.enc_heads, 0);
        assert_eq!(c.tf_dim % c.tf_heads, 0);
        let official: std::collections::HashSet<String> = expected_keys(&Config::official()).into_iter().map(|k| k.0).collect();
        let keys = expected_keys(&c);
        assert!(keys.iter().all(|(k, _)| official.contains(k)), "{}: every name is an official name", c.name);
        let per_enc = 18;
        let per_tf = 16;
        assert_eq!(keys.len(), 511 - 12 * per_enc - 16 * per_tf + c.enc_layers * per_enc + c.tf_layers * per_tf);
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<Config>(&json).unwrap(), c);
    }
}
